//! `cash-cache-server`: the policy cache process of a run (started by the supervisor when
//! `cache.serve` is on).

fn main() -> std::process::ExitCode {
    cash_proto::process::run_binary(
        "cash-cache-server",
        "Ranks the stored policies and the run's online policy for the actors' queries (iceoryx2) \
         and for other tools (HTTP JSON on loopback).",
        cash_cache_server::service::run_process,
    )
}
