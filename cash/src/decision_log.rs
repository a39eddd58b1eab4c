//! The format of `cash-decisions-<actor>.csv`, the log of every CASH decision an actor makes
//! (written by the actor's CASH mode, read by `deploy/cash decisions`): one row per decision.

/// The log's columns: the run's env steps and the environment of the decision; the chosen
/// policy's id; the Kendall tau distance and ε of the best and the runner-up policy; the gap
/// between them; the trust horizon m and the simulated env steps the decision cost; the change
/// of the online value; the best rollout estimate and the online policy's.
pub const HEADER: &str = "env_steps,env,chosen,distance,runner_up_distance,epsilon,runner_up_epsilon,gap,trust_steps,sim_env_steps,value_change,best_estimate,online_estimate";

/// The name of actor `actor`'s decision log in the run directory.
pub fn file_name(actor: usize) -> String {
    format!("cash-decisions-{actor}.csv")
}
