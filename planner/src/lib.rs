//! The planner: TD-MPC's MPPI ([`mppi::plan`]) or LOOP's ARC ([`arc::plan`]), each planning a
//! batch of environments in one batched computation, behind one iceoryx2 request-response
//! service ([`service`]) that serves whichever the run's learner algorithm needs. MPPI's
//! settings are the run config's `[planner]` section, ARC's are in `[loop]`.

pub mod arc;
pub mod method;
pub mod mppi;
pub mod rollout;
pub mod sampling;
pub mod service;
pub mod values;
pub mod video;

pub use cash_proto::config::PlannerConfig;
