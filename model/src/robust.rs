//! Consensus starts for the scalar fit (eq. 7) and the dip-invariance alignment: estimates that a minority of
//! disturbed poses cannot move, from which the least-squares fits are then restarted on the clean poses only.
//!
//! A least-squares fit over every pose bends toward a disturbed pose and then hides it: its residuals shrink,
//! and a spread (MAD) of those residuals is inflated by the very outliers it should expose. Here each candidate
//! estimate comes from a minimal subset of poses — nine for an ellipsoid (eq. 7's nine parameters), four for the
//! alignment (three angles and `sin δ`) — and is scored by the **median** of the absolute residuals of all poses
//! in units of each pose's own noise (least median of squares, Rousseeuw 1984; precisely the `⌊(n + p + 1)/2⌋`-th
//! smallest, which ignores any minority of up to `⌊(n − p)/2⌋` poses, and never more than the 70 % quantile).
//! That is the estimate's breakdown point: at least 30 % from 15 poses on (the ellipsoid's nine parameters),
//! 42 % of 60 poses, approaching 50 %; so many poses can be arbitrarily wrong and the best candidate still comes
//! from a clean subset, provided one is drawn. Subsets are drawn at random (seeded, so
//! every run on the same data gives the same answer) until a clean one has been drawn with probability
//! [`CONFIDENCE`] at a clean share of [`DESIGN_CLEAN_SHARE`], or at the lower share the best candidate explains,
//! and at most [`MAX_TRIALS`] times.
//!
//! Minimal-subset estimates are noisy (nine poses fix nine parameters exactly), so the best candidate is then
//! refined by least squares on the poses it explains within `2.5 × 1.4826·(1 + 5/(n − p))·median` (the
//! LMedS inlier rule), and the caller iterates from there with absolute thresholds from each pose's own noise.

use nalgebra::{Matrix3, Matrix4, SMatrix, SVector, Vector3, Vector4};
use rand_chacha::rand_core::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::align::DirectionPair;
use crate::scalar::{params_from_sensitivity, sigma_of_magnitude, Observation};
use crate::triad::{misalignment_matrix_derivatives, ScalarParams, SCALAR_PARAM_COUNT};

/// Probability with which at least one drawn subset is free of disturbed poses.
pub const CONFIDENCE: f64 = 0.999;

/// Most subsets drawn for one estimate (bounds the time on pose sets with a large disturbed share).
pub const MAX_TRIALS: usize = 600;

/// Poses a candidate is ranked on, at most (see [`consensus_scalar`]).
pub const RANKED_POSES: usize = 64;

/// The clean share the number of subsets is planned for at least: 70 % (up to 30 % of poses disturbed). When the
/// best candidate explains fewer poses, more subsets are drawn, up to [`MAX_TRIALS`].
pub const DESIGN_CLEAN_SHARE: f64 = 0.7;

/// A consensus estimate: the best candidate, the poses it explains, and its robust scale.
#[derive(Debug, Clone, PartialEq)]
pub struct Consensus<P> {
    /// The best minimal-subset estimate.
    pub estimate: P,
    /// Indices of the poses within the LMedS inlier rule of that estimate.
    pub inliers: Vec<usize>,
    /// The LMedS order statistic (the `⌊(n + p + 1)/2⌋`-th smallest) of the absolute normalised residuals of
    /// all poses, in units of their own noise.
    pub median_abs_z: f64,
    /// Subsets drawn.
    pub trials: usize,
}

/// Subsets needed so that one is clean with probability [`CONFIDENCE`] when a share `w` of poses is clean.
fn trials_needed(w: f64, subset: usize) -> usize {
    let p_clean = w.clamp(1e-3, 1.0).powi(subset as i32);
    if p_clean >= 1.0 - 1e-12 {
        return 1;
    }
    let t = (1.0 - CONFIDENCE).ln() / (-p_clean).ln_1p();
    (t.ceil() as usize).clamp(1, MAX_TRIALS)
}

/// `k` distinct indices below `n`.
fn draw<const K: usize>(rng: &mut ChaCha8Rng, n: usize) -> [usize; K] {
    let mut out = [0usize; K];
    let mut k = 0;
    while k < K {
        let i = (rng.next_u64() % n as u64) as usize;
        if !out[..k].contains(&i) {
            out[k] = i;
            k += 1;
        }
    }
    out
}

/// The `h`-th smallest of `v` with `h` from [`h_of`]: the order statistic of least median of squares that has
/// the highest breakdown point, `⌊(n − p)/2⌋/n`, for `p` parameters (Rousseeuw & Leroy 1987, §3.4). The plain
/// median would do for many poses, but with `n` near `2p` it is met by the subset's own `p` exact fits plus a
/// couple of chance agreements.
fn lmeds_order_statistic(v: &mut [f64], params: usize) -> (f64, usize) {
    let n = v.len();
    let h = h_of(n, params);
    let (_, nth, _) = v.select_nth_unstable_by(h - 1, f64::total_cmp);
    (*nth, h)
}

/// The order statistic a candidate is ranked by: `⌊(n + p + 1)/2⌋` (LMedS's best breakdown), but never more
/// than `⌈(1 − 0.3)·n⌉`, so that 30 % of disturbed poses are tolerated even where `n` is near `2p` (20 poses
/// for nine parameters), as long as the clean poses outnumber the parameters.
fn h_of(n: usize, params: usize) -> usize {
    let lmeds = (n + params).div_ceil(2);
    let design = (DESIGN_CLEAN_SHARE * n as f64).ceil() as usize;
    lmeds.min(design).clamp(params.min(n), n).max(1)
}

/// Φ⁻¹(p) for p in (0.5, 1): Abramowitz & Stegun 26.2.23 (error below 4.5·10⁻⁴).
fn normal_quantile(p: f64) -> f64 {
    let t = (-2.0 * (1.0 - p).max(1e-300).ln()).sqrt();
    t - (2.515517 + 0.802853 * t + 0.010328 * t * t)
        / (1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t * t * t)
}

/// The LMedS inlier rule: poses whose `|z|` is within 2.5 robust standard deviations, the robust standard
/// deviation being the `h`-th order statistic of `|z|` over its expectation for a standard normal,
/// `Φ⁻¹((1 + h/n)/2)`, times the small-sample factor `1 + 5/(n − p)` (Rousseeuw & Leroy 1987); never below
/// `floor`.
fn lmeds_inliers(
    abs_z: &[f64],
    order_stat: f64,
    h: usize,
    params: usize,
    floor: f64,
) -> Vec<usize> {
    let n = abs_z.len();
    let expected = normal_quantile(0.5 * (1.0 + h as f64 / n as f64)).max(0.1);
    let s0 = (1.0 + 5.0 / (n.saturating_sub(params).max(1)) as f64) * order_stat / expected;
    let cut = (2.5 * s0).max(floor);
    (0..n).filter(|&i| abs_z[i] <= cut).collect()
}

/// The ellipsoid through exactly nine readings as scalar parameters for `|u| = q` (the algebraic fit of
/// [`crate::scalar::fit_ellipsoid`] on a minimal subset, solved directly); `None` when the nine do not fix a
/// positive-definite ellipsoid.
fn ellipsoid_through(points: &[Vector3<f64>; 9], q: f64) -> Option<ScalarParams> {
    let mean = points.iter().sum::<Vector3<f64>>() / 9.0;
    let rho = (points
        .iter()
        .map(|p| (p - mean).norm_squared())
        .sum::<f64>()
        / 9.0)
        .sqrt();
    if !(rho.is_finite() && rho > 0.0) {
        return None;
    }
    let mut d = SMatrix::<f64, 9, 9>::zeros();
    for (i, p) in points.iter().enumerate() {
        let x = (p - mean) / rho;
        let row = [
            x.x * x.x,
            x.y * x.y,
            x.z * x.z,
            2.0 * x.x * x.y,
            2.0 * x.x * x.z,
            2.0 * x.y * x.z,
            2.0 * x.x,
            2.0 * x.y,
            2.0 * x.z,
        ];
        for (j, v) in row.iter().enumerate() {
            d[(i, j)] = *v;
        }
    }
    let v = d.lu().solve(&SVector::<f64, 9>::repeat(1.0))?;
    let a = Matrix3::new(v[0], v[3], v[4], v[3], v[1], v[5], v[4], v[5], v[2]);
    let g = Vector3::new(v[6], v[7], v[8]);
    let c = -(a.try_inverse()? * g);
    let k = 1.0 + c.dot(&(a * c));
    if !(k.is_finite() && k > 0.0) {
        return None;
    }
    let e = a / (k * rho * rho);
    let center = mean + c * rho;
    let p = (e * (q * q)).try_inverse()?;
    let l = p.cholesky()?.l();
    params_from_sensitivity(&l, center)
}

/// `|z|` of every observation for parameters `p`: `||u| − q|` over its own noise.
fn abs_z_scalar(obs: &[Observation], p: &ScalarParams, q: f64, out: &mut Vec<f64>) -> bool {
    let Some(n_inv) = p.correction() else {
        return false;
    };
    out.clear();
    for o in obs {
        let u = n_inv * (o.reading - p.bias);
        out.push(((u.norm() - q) / sigma_of_magnitude(&n_inv, &u, &o.sigma, q)).abs());
    }
    true
}

/// Least-median consensus for one triad's scalar parameters (eq. 7) over minimal subsets of nine poses.
/// `None` when no subset gives a valid ellipsoid (the poses do not determine one).
pub fn consensus_scalar(obs: &[Observation], q: f64, seed: u64) -> Option<Consensus<ScalarParams>> {
    let n = obs.len();
    if n < SCALAR_PARAM_COUNT + 1 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // Candidates are ranked on at most RANKED_POSES poses spread over the set: the order statistic of 64 poses
    // ranks as well as that of 2000, at a thirtieth of the cost.
    let ranked: Vec<Observation> = if n > RANKED_POSES {
        (0..RANKED_POSES)
            .map(|k| obs[k * n / RANKED_POSES])
            .collect()
    } else {
        obs.to_vec()
    };
    let mut best: Option<(f64, ScalarParams)> = None;
    let mut z = Vec::with_capacity(n);
    let mut scratch = Vec::with_capacity(n);
    let mut needed = trials_needed(DESIGN_CLEAN_SHARE, SCALAR_PARAM_COUNT);
    let mut trials = 0;
    while trials < needed {
        trials += 1;
        let idx: [usize; 9] = draw(&mut rng, n);
        let points = idx.map(|i| obs[i].reading);
        let Some(p) = ellipsoid_through(&points, q) else {
            continue;
        };
        if !abs_z_scalar(&ranked, &p, q, &mut z) {
            continue;
        }
        scratch.clear();
        scratch.extend_from_slice(&z);
        let (med, h) = lmeds_order_statistic(&mut scratch, SCALAR_PARAM_COUNT);
        if best.as_ref().is_none_or(|(m, _)| med < *m) {
            best = Some((med, p));
            let clean = lmeds_inliers(&z, med, h, SCALAR_PARAM_COUNT, 0.0).len() as f64
                / ranked.len() as f64;
            needed = needed.max(trials_needed(clean, SCALAR_PARAM_COUNT));
        }
    }
    let (_, estimate) = best?;
    abs_z_scalar(obs, &estimate, q, &mut z);
    scratch.clear();
    scratch.extend_from_slice(&z);
    let (med, h) = lmeds_order_statistic(&mut scratch, SCALAR_PARAM_COUNT);
    Some(Consensus {
        inliers: lmeds_inliers(&z, med, h, SCALAR_PARAM_COUNT, 3.0),
        estimate,
        median_abs_z: med,
        trials,
    })
}

/// The alignment as the small-angle linear model `dᵢ·nᵢ + aᵢ·ω − sin δ` (with `aᵢ = ∂(dᵢᵀMᵀnᵢ)/∂ω` at ω = 0):
/// the consensus estimate `(ω, sin δ)`.
pub type LinearAlignment = Vector4<f64>;

/// Least-median consensus for the alignment and dip over minimal subsets of four poses, on the small-angle
/// linear model (the misalignment is degrees at most, so the model's error is far below the noise once the
/// least-squares fit restarts from it).
pub fn consensus_dip(pairs: &[DirectionPair], seed: u64) -> Option<Consensus<LinearAlignment>> {
    let n = pairs.len();
    if n < 5 {
        return None;
    }
    let dm = misalignment_matrix_derivatives(&Vector3::zeros());
    // Row i: [aᵢ, −1]·x = −dᵢ·nᵢ, all over σᵢ.
    let rows: Vec<(Vector4<f64>, f64)> = pairs
        .iter()
        .map(|p| {
            let a = Vector3::from_fn(|k, _| p.down.dot(&(dm[k].transpose() * p.field)));
            (
                Vector4::new(a.x, a.y, a.z, -1.0) / p.sigma_rad,
                -p.down.dot(&p.field) / p.sigma_rad,
            )
        })
        .collect();
    let abs_z = |x: &Vector4<f64>, out: &mut Vec<f64>| {
        out.clear();
        out.extend(rows.iter().map(|(r, b)| (r.dot(x) - b).abs()));
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(f64, Vector4<f64>)> = None;
    let mut z = Vec::with_capacity(n);
    let mut scratch = Vec::with_capacity(n);
    let mut needed = trials_needed(DESIGN_CLEAN_SHARE, 4);
    let mut trials = 0;
    while trials < needed {
        trials += 1;
        let idx: [usize; 4] = draw(&mut rng, n);
        let a = Matrix4::from_rows(&idx.map(|i| rows[i].0.transpose()));
        let b = Vector4::from(idx.map(|i| rows[i].1));
        let Some(x) = a.lu().solve(&b) else {
            continue;
        };
        if !(x.iter().all(|v| v.is_finite()) && x[3].abs() <= 1.0) {
            continue;
        }
        abs_z(&x, &mut z);
        scratch.clear();
        scratch.extend_from_slice(&z);
        let (med, h) = lmeds_order_statistic(&mut scratch, 4);
        if best.as_ref().is_none_or(|(m, _)| med < *m) {
            best = Some((med, x));
            let clean = lmeds_inliers(&z, med, h, 4, 0.0).len() as f64 / n as f64;
            needed = needed.max(trials_needed(clean, 4));
        }
    }
    let (med, estimate) = best?;
    abs_z(&estimate, &mut z);
    Some(Consensus {
        inliers: lmeds_inliers(&z, med, h_of(n, 4), 4, 3.0),
        estimate,
        median_abs_z: med,
        trials,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn trials_follow_the_clean_share() {
        assert_eq!(trials_needed(1.0, 9), 1);
        // 0.7⁹ ≈ 0.040: ln(0.001)/ln(0.960) ≈ 165.
        let t = trials_needed(0.7, 9);
        assert!((160..=170).contains(&t), "{t}");
        assert_eq!(trials_needed(0.01, 9), MAX_TRIALS);
    }

    #[test]
    fn an_exact_ellipsoid_is_recovered_from_nine_points() {
        let truth = ScalarParams {
            scale: Vector3::new(1.05, 0.97, 1.01),
            nonorthogonality_cos: Vector3::new(0.01, -0.02, 0.015),
            bias: Vector3::new(3.0, -2.0, 5.0),
        };
        let n = truth.sensitivity();
        let dirs = [
            Vector3::new(1.0, 0.1, 0.2),
            Vector3::new(-0.3, 1.0, 0.1),
            Vector3::new(0.2, -0.4, 1.0),
            Vector3::new(-1.0, 0.3, -0.2),
            Vector3::new(0.4, -1.0, 0.3),
            Vector3::new(0.1, 0.2, -1.0),
            Vector3::new(0.7, 0.7, 0.1),
            Vector3::new(-0.6, 0.2, 0.8),
            Vector3::new(0.3, -0.7, -0.6),
        ];
        let points = dirs.map(|d| n * (d.normalize() * 50.0) + truth.bias);
        let p = ellipsoid_through(&points, 50.0).unwrap();
        let (a, b) = (p.to_vector(), truth.to_vector());
        for k in 0..9 {
            assert!((a[k] - b[k]).abs() < 1e-9, "{k}: {} vs {}", a[k], b[k]);
        }
    }
}
