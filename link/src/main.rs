//! `cash-link`: a run's services across hosts (started by the supervisor of every host of a
//! multi-host run).

fn main() -> std::process::ExitCode {
    cash_proto::process::run_binary(
        "cash-link",
        "Carries the run's transitions, parameters and metrics between this host and the others \
         through iceoryx2's link over zenoh.",
        cash_link::run_process,
    )
}
