//! Kendall tau distance between two rankings of the same K candidate actions, each given by a
//! score per candidate (a higher score ranks higher).
//!
//! CASH (Definition 1) uses the un-normalised distance: the number of discordant pairs, the pairs
//! the two scores order oppositely. A pair tied in exactly one ranking counts `tie_penalty`
//! (CASH's tie handling; ½ is the usual choice, Fagin et al.'s K^(p)), a pair tied in both counts
//! nothing. [`Pairs`] keeps every class of pair apart, so the same counts give SciPy's τ-b
//! ([`Pairs::tau_b`]) as well, which is how the tests check them against SciPy.
//!
//! Two algorithms, kept equal by the tests: [`pairs_quadratic`] walks the K(K−1)/2 pairs and
//! allocates nothing (fastest for the few candidates of a continuous-action query);
//! [`pairs_merge`] is Knight's O(K log K) algorithm (sort by the first score, count the second
//! score's inversions by merge sort) for large K. [`pairs`] picks by K. Scores must be finite;
//! the query validates them before they get here.

use std::cmp::Ordering;

/// Up to this many candidates [`pairs`] uses the quadratic walk. Measured with
/// `cargo run --release -p cash-cache-server --example kendall_crossover` on this project's 2-core
/// machine: the walk takes 0.09 µs at K = 8 against the merge's 0.31, 3.5 against 3.8 at K = 64,
/// and falls behind from K ≈ 80 on (8.1 against 5.0 µs at K = 96).
pub const QUADRATIC_UP_TO: usize = 64;

/// Every pair of candidates, by how the two rankings order it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Pairs {
    /// All K(K−1)/2 pairs.
    pub total: u64,
    /// Pairs ordered oppositely by the two rankings.
    pub discordant: u64,
    /// Pairs tied in the first ranking only.
    pub tied_first: u64,
    /// Pairs tied in the second ranking only.
    pub tied_second: u64,
    /// Pairs tied in both.
    pub tied_both: u64,
}

impl Pairs {
    /// Pairs ordered the same way by both rankings.
    pub fn concordant(&self) -> u64 {
        self.total - self.discordant - self.tied_first - self.tied_second - self.tied_both
    }

    /// CASH's distance: discordant pairs, plus `tie_penalty` for each pair tied in exactly one
    /// ranking.
    pub fn distance(&self, tie_penalty: f64) -> f64 {
        self.discordant as f64 + tie_penalty * (self.tied_first + self.tied_second) as f64
    }

    /// Kendall's τ-b (SciPy's `kendalltau` default); NaN when either ranking is all ties.
    pub fn tau_b(&self) -> f64 {
        let (c, d) = (self.concordant() as f64, self.discordant as f64);
        let first = c + d + self.tied_second as f64;
        let second = c + d + self.tied_first as f64;
        (c - d) / (first * second).sqrt()
    }
}

/// The pair counts of scores `a` and `b` (same length), by the quadratic walk.
///
/// # Panics
/// If the lengths differ (a caller's bug: queries are validated first).
pub fn pairs_quadratic(a: &[f64], b: &[f64]) -> Pairs {
    assert_eq!(a.len(), b.len(), "two rankings of the same candidates");
    let mut p = Pairs {
        total: pair_count(a.len() as u64),
        ..Pairs::default()
    };
    // Branch-free counting over the signs of the score differences: the pairs' classes are
    // data-dependent, so branches on them would mispredict about half the time.
    for i in 0..a.len() {
        let (ai, bi) = (a[i], b[i]);
        for j in i + 1..a.len() {
            let sa = sign(ai - a[j]);
            let sb = sign(bi - b[j]);
            p.discordant += u64::from(sa * sb < 0);
            p.tied_first += u64::from(sa == 0 && sb != 0);
            p.tied_second += u64::from(sb == 0 && sa != 0);
            p.tied_both += u64::from(sa == 0 && sb == 0);
        }
    }
    p
}

/// Reusable buffers of [`pairs_merge`], so that ranking many policies against the same rollout
/// estimates allocates once.
#[derive(Debug, Default)]
pub struct MergeScratch {
    order: Vec<usize>,
    second: Vec<f64>,
    buffer: Vec<f64>,
}

/// The pair counts of scores `a` and `b` (same length), by Knight's algorithm.
///
/// # Panics
/// If the lengths differ.
pub fn pairs_merge(a: &[f64], b: &[f64], scratch: &mut MergeScratch) -> Pairs {
    assert_eq!(a.len(), b.len(), "two rankings of the same candidates");
    let k = a.len();
    let by_first = &mut scratch.order;
    by_first.clear();
    by_first.extend(0..k);
    by_first.sort_unstable_by(|&i, &j| order(a[i], a[j]).then(order(b[i], b[j])));

    // Ties in the first ranking, and in both, are runs of the sorted order.
    let tied_a = runs(by_first, |&i, &j| order(a[i], a[j]) == Ordering::Equal);
    let tied_ab = runs(by_first, |&i, &j| {
        order(a[i], a[j]) == Ordering::Equal && order(b[i], b[j]) == Ordering::Equal
    });

    // In that order, a pair is discordant exactly when its second scores are inverted (pairs
    // tied in `a` are sorted by `b`, so they never are).
    let second = &mut scratch.second;
    second.clear();
    second.extend(by_first.iter().map(|&i| b[i]));
    scratch.buffer.resize(k, 0.0);
    let discordant = sort_counting_inversions(second, &mut scratch.buffer);
    // Sorted now: ties in the second ranking are its runs.
    let tied_b = runs(second, |&x, &y| order(x, y) == Ordering::Equal);

    Pairs {
        total: pair_count(k as u64),
        discordant,
        tied_first: tied_a - tied_ab,
        tied_second: tied_b - tied_ab,
        tied_both: tied_ab,
    }
}

/// The pair counts by whichever algorithm is faster for this K.
pub fn pairs(a: &[f64], b: &[f64], scratch: &mut MergeScratch) -> Pairs {
    if a.len() <= QUADRATIC_UP_TO {
        pairs_quadratic(a, b)
    } else {
        pairs_merge(a, b, scratch)
    }
}

/// −1, 0 or 1 (0 for ±0; NaN, which validated scores never hold, counts as a tie).
fn sign(x: f64) -> i32 {
    i32::from(x > 0.0) - i32::from(x < 0.0)
}

/// Numeric order in which −0 and +0 tie, total (NaN, which validated scores never hold, sorts
/// last instead of breaking the sort).
fn order(x: f64, y: f64) -> Ordering {
    if x == y {
        Ordering::Equal
    } else {
        x.total_cmp(&y)
    }
}

fn pair_count(n: u64) -> u64 {
    n * n.saturating_sub(1) / 2
}

/// Pairs within runs of consecutive equal elements.
fn runs<T>(sorted: &[T], equal: impl Fn(&T, &T) -> bool) -> u64 {
    let mut pairs = 0;
    let mut run = 1u64;
    for w in sorted.windows(2) {
        if equal(&w[0], &w[1]) {
            run += 1;
        } else {
            pairs += pair_count(run);
            run = 1;
        }
    }
    pairs + pair_count(run)
}

/// Sorts `v` ascending (bottom-up merge sort, stable) and returns the number of strict
/// inversions, pairs i < j with v[i] > v[j]. `buffer` has `v`'s length.
fn sort_counting_inversions(v: &mut [f64], buffer: &mut [f64]) -> u64 {
    let n = v.len();
    let mut inversions = 0u64;
    let mut width = 1;
    while width < n {
        let mut start = 0;
        while start < n {
            let mid = (start + width).min(n);
            let end = (start + 2 * width).min(n);
            let (mut i, mut j, mut out) = (start, mid, start);
            while i < mid && j < end {
                // Taking the left one on ties keeps equal values from counting.
                if order(v[j], v[i]) == Ordering::Less {
                    buffer[out] = v[j];
                    inversions += (mid - i) as u64;
                    j += 1;
                } else {
                    buffer[out] = v[i];
                    i += 1;
                }
                out += 1;
            }
            buffer[out..out + mid - i].copy_from_slice(&v[i..mid]);
            out += mid - i;
            buffer[out..out + end - j].copy_from_slice(&v[j..end]);
            start = end;
        }
        v.copy_from_slice(buffer);
        width *= 2;
    }
    inversions
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn definition_1_on_small_cases() {
        let mut s = MergeScratch::default();
        let same = [1.0, 2.0, 3.0, 4.0];
        let reversed = [4.0, 3.0, 2.0, 1.0];
        for f in [pairs_quadratic, |a: &[f64], b: &[f64]| {
            pairs_merge(a, b, &mut MergeScratch::default())
        }] {
            assert_eq!(f(&same, &same).distance(0.5), 0.0);
            assert_eq!(f(&same, &reversed).distance(0.5), 6.0, "all K(K−1)/2 pairs");
        }
        // One swap of neighbours is one discordant pair.
        let p = pairs(&same, &[1.0, 3.0, 2.0, 4.0], &mut s);
        assert_eq!((p.discordant, p.concordant()), (1, 5));
        // Candidates 0 and 1 tied in the second ranking only: half a pair with p = ½.
        let p = pairs(&same, &[1.0, 1.0, 3.0, 4.0], &mut s);
        assert_eq!((p.tied_second, p.discordant), (1, 0));
        assert_eq!(p.distance(0.5), 0.5);
        assert_eq!(p.distance(1.0), 1.0);
        // Tied in both counts nothing.
        let p = pairs(&[1.0, 1.0, 2.0], &[5.0, 5.0, 0.0], &mut s);
        assert_eq!((p.tied_both, p.discordant, p.distance(0.5)), (1, 2, 2.0));
        // Scaling and shifting a ranking's scores changes nothing: the invariance CASH relies on.
        let q = [0.3, -1.2, 4.0, 2.5, 2.5];
        let scaled: Vec<f64> = q.iter().map(|x| 3.0 * x - 7.0).collect();
        assert_eq!(pairs(&q, &scaled, &mut s).distance(0.5), 0.0);
        assert_eq!(pairs(&[], &[], &mut s), Pairs::default());
        assert_eq!(pairs(&[1.0], &[2.0], &mut s), Pairs::default());
    }

    /// Scores with many ties: small integers.
    fn tied_scores(k: usize) -> impl Strategy<Value = (Vec<f64>, Vec<f64>)> {
        (
            prop::collection::vec(0..4i32, k),
            prop::collection::vec(0..4i32, k),
        )
            .prop_map(|(a, b)| {
                let f = |v: Vec<i32>| v.into_iter().map(f64::from).collect();
                (f(a), f(b))
            })
    }

    proptest! {
        #[test]
        fn the_two_algorithms_agree_on_every_class_of_pair(
            (a, b) in (0usize..200).prop_flat_map(tied_scores),
            real in prop::collection::vec(-1e3f64..1e3, 0..200),
        ) {
            let mut s = MergeScratch::default();
            prop_assert_eq!(pairs_quadratic(&a, &b), pairs_merge(&a, &b, &mut s));
            // Tie-free (almost surely) real scores against themselves reversed and shuffled.
            let reversed: Vec<f64> = real.iter().rev().copied().collect();
            prop_assert_eq!(pairs_quadratic(&real, &reversed), pairs_merge(&real, &reversed, &mut s));
            let p = pairs_quadratic(&a, &b);
            prop_assert_eq!(p.concordant() + p.discordant + p.tied_first + p.tied_second + p.tied_both, p.total);
        }
    }
}
