//! `cash-planner`: the planner process of a run (started by the supervisor).

fn main() -> std::process::ExitCode {
    cash_proto::process::run_binary(
        "cash-planner",
        "Answers the actors' plan requests with MPPI over the learner's latest world model.",
        cash_planner::service::run_process,
    )
}
