//! CASH's two horizons: how far each candidate is rolled out (n*, Lemma 1) and how long the chosen
//! policy acts (m, Lemma 3 in the sound form of DESIGN.md).

/// n* of Lemma 1 for a run, uncapped: `cash.rollout_cost`, `cash.reward_max` times
/// `env.action_repeat` (an agent step's reward is bounded by the env step's times the repeat)
/// and γ = `tdmpc.discount` (kept below 1).
pub fn run_rollout_horizon(config: &cash_proto::RunConfig) -> usize {
    let c = &config.cash;
    let r_max = c.reward_max * f64::from(config.env.action_repeat);
    rollout_horizon(c.rollout_cost, r_max, config.tdmpc.discount.min(1.0 - 1e-9))
}

/// n* of Lemma 1: the rollout length minimising the bound's error γⁿ·B/2 plus the rollout cost
/// c·n, `round(ln(B·g/c) / g)` with B = 2·R_max/(1−γ) and g = ln(1/γ), clamped to at least 1
/// (the paper's condition for a positive n* is B·g > c).
///
/// `cost` is the cost of one simulated step in reward units, `r_max` the largest |reward|.
pub fn rollout_horizon(cost: f64, r_max: f64, gamma: f64) -> usize {
    assert!(cost > 0.0 && r_max > 0.0 && (0.0..1.0).contains(&gamma) && gamma > 0.0);
    let b = 2.0 * r_max / (1.0 - gamma);
    let g = (1.0 / gamma).ln();
    let n = ((b * g / cost).ln() / g).round();
    if n.is_finite() && n >= 1.0 {
        n as usize
    } else {
        1
    }
}

/// m of Lemma 3 as printed: L_Q·d / (2·(ε_c* − ε_c̄)). With the best policy's error below the
/// runner-up's (as it is when the best was chosen by error) it is negative, and its units are
/// 1/steps; kept to document the correction, not used.
pub fn trust_horizon_as_printed(eps_best: f64, eps_runner_up: f64, lq_d: f64) -> f64 {
    lq_d / (2.0 * (eps_best - eps_runner_up))
}

/// m in the sound form: the gap ε_c̄ − ε_c* closes at most 2·L_Q·d per step (the best policy's
/// error grows by L_Q·d, the runner-up's shrinks by as much), so the chosen policy stays the best
/// for (ε_c̄ − ε_c*) / (2·L_Q·d) steps. Clamped to [1, `max`]; with no runner-up or no observed
/// change of Q (`lq_d` = 0) it is `max`.
pub fn trust_horizon(eps_best: f64, eps_runner_up: Option<f64>, lq_d: f64, max: usize) -> usize {
    let Some(runner_up) = eps_runner_up else {
        return max.max(1);
    };
    if lq_d <= 0.0 {
        return max.max(1);
    }
    let m = (runner_up - eps_best) / (2.0 * lq_d);
    if m.is_finite() {
        (m.floor().max(1.0) as usize).min(max.max(1))
    } else {
        1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lemma_1_minimises_the_bound_plus_cost() {
        let (c, r, gamma) = (0.05, 1.0, 0.95);
        let n = rollout_horizon(c, r, gamma);
        // The objective of Lemma 1 over integers: its minimiser is n* or a neighbour.
        let b = 2.0 * r / (1.0 - gamma);
        let objective = |n: f64| gamma.powf(n) * b + c * n;
        let best = (1..400)
            .min_by(|&x, &y| objective(x as f64).total_cmp(&objective(y as f64)))
            .unwrap();
        assert!(
            (n as i64 - best as i64).abs() <= 1,
            "n* = {n}, argmin = {best}"
        );
        // Expensive rollouts shorten it; a cost above B·g gives the clamp.
        assert!(rollout_horizon(1.0, r, gamma) < n);
        assert_eq!(rollout_horizon(1e6, r, gamma), 1);
        // Longer horizons (γ → 1) lengthen it.
        assert!(rollout_horizon(c, r, 0.99) > n);
    }

    #[test]
    fn lemma_3_as_printed_is_negative_and_the_sound_form_is_not() {
        // Best error 0.2, runner-up 1.0, Q changes at most 0.1 per step.
        assert!(trust_horizon_as_printed(0.2, 1.0, 0.1) < 0.0);
        assert_eq!(
            trust_horizon(0.2, Some(1.0), 0.1, 100),
            4,
            "(1.0 − 0.2) / (2·0.1)"
        );
        assert_eq!(
            trust_horizon(0.2, Some(0.25), 0.1, 100),
            1,
            "clamped to one step"
        );
        assert_eq!(
            trust_horizon(0.2, Some(100.0), 0.1, 50),
            50,
            "clamped to the maximum"
        );
        assert_eq!(trust_horizon(0.2, None, 0.1, 50), 50, "no runner-up");
        assert_eq!(
            trust_horizon(0.2, Some(1.0), 0.0, 50),
            50,
            "Q never changed"
        );
    }
}
