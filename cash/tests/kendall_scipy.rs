//! Our Kendall tau counts against SciPy's `kendalltau` on recorded cases
//! (`cash/fixtures/kendall_scipy.json`, written by `scripts/kendall_fixtures.py`).

use cash::kendall::{pairs_merge, pairs_quadratic, MergeScratch};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    scipy: String,
    cases: Vec<Case>,
}

#[derive(Deserialize)]
struct Case {
    a: Vec<f64>,
    b: Vec<f64>,
    ties: bool,
    tau_b: f64,
}

#[test]
fn counts_reproduce_scipy_kendalltau() {
    let text = include_str!("../fixtures/kendall_scipy.json");
    let fixture: Fixture = serde_json::from_str(text).unwrap();
    assert!(fixture.cases.len() >= 60, "SciPy {}", fixture.scipy);
    let mut scratch = MergeScratch::default();
    let mut tie_free = 0;
    for case in &fixture.cases {
        let k = case.a.len();
        let ours = pairs_merge(&case.a, &case.b, &mut scratch);
        assert_eq!(ours, pairs_quadratic(&case.a, &case.b), "K = {k}");
        assert!(
            (ours.tau_b() - case.tau_b).abs() < 1e-12,
            "K = {k}: τ-b {} vs SciPy {}",
            ours.tau_b(),
            case.tau_b
        );
        if !case.ties {
            tie_free += 1;
            // Definition 1 without ties: discordant = (1 − τ)·K(K−1)/4.
            let expected = (1.0 - case.tau_b) * (k * (k - 1)) as f64 / 4.0;
            assert_eq!(ours.discordant as f64, expected.round(), "K = {k}");
            assert!((ours.distance(0.5) - expected).abs() < 1e-6, "K = {k}");
        }
    }
    assert!(tie_free >= 30);
}
