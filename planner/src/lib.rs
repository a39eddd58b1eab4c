//! The planner service (TD-MPC's MPPI and LOOP's ARC over iceoryx2 request-response).
//!
//! Only its settings exist so far, in the run config's `[planner]` section; the service itself
//! comes with the TD-MPC issue. Nothing here pretends to plan.

pub use cash_proto::config::PlannerConfig;
