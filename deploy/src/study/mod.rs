//! The first empirical study of CASH, tabular part: Q-learning against CASH on a family of
//! gridworlds with caches that help, relate, do not relate, or oppose (`cash-study` runs it).

pub mod gridworld;
pub mod tabular;
