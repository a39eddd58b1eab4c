//! The planner (TD-MPC's MPPI; LOOP's ARC later): [`mppi::plan`] plans a batch of environments in
//! one batched computation. The iceoryx2 request-response service around it comes next (see the
//! README's status table); its settings are the run config's `[planner]` section.

pub mod mppi;
pub mod service;

pub use cash_proto::config::PlannerConfig;
