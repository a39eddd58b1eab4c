//! `cash-learner`: the learner process of a run (started by the supervisor).

fn main() -> std::process::ExitCode {
    cash_proto::process::run_binary(
        "cash-learner",
        "Trains on the transitions the actors publish and broadcasts the policy parameters.",
        cash_learner::run_process,
    )
}
