//! A stop signal is seen by every later check, not only by the first one that reads it: iceoryx2
//! hands a signal to one reader, and a reader that drops the answer (an actor whose plan request
//! the signal cut short falls back to its policy network) used to leave the process running on
//! without a supervisor. Its own test binary: the latch holds for the rest of the process.

use std::time::{Duration, Instant};

use cash_proto::process::capture_stop_signals;
use cash_proto::services::{sleep_until_woken, stop_requested};
use iceoryx2::prelude::*;

#[test]
fn a_stop_signal_is_seen_by_every_later_check() {
    assert!(!capture_stop_signals(), "no signal sent yet");
    assert!(!stop_requested());
    // SAFETY: raise(3) only sends a signal to this process; capture_stop_signals installed the
    // handler, so the signal is recorded instead of ending the process.
    assert_eq!(unsafe { libc::raise(libc::SIGTERM) }, 0);
    // The first reader takes iceoryx2's record of the signal; the rest still see it.
    assert!(stop_requested());
    assert!(stop_requested());
    let waitset = WaitSetBuilder::new().create::<ipc::Service>().unwrap();
    let started = Instant::now();
    assert!(
        !sleep_until_woken(&waitset, Duration::from_secs(20)).unwrap(),
        "a wait after the signal reports the stop"
    );
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "and returns at once, not after its timeout: {:?}",
        started.elapsed()
    );
    assert!(stop_requested());
}
