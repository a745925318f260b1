//! The statistics the study reports: moving averages over episodes and means over seeds with a
//! 95 % confidence band (Student's t, as the thesis's plots).

/// Trailing moving average with window `w` (the first `w − 1` entries average what exists).
/// Shape: same length as `xs`.
pub fn moving_average(xs: &[f64], w: usize) -> Vec<f64> {
    let w = w.max(1);
    let mut out = Vec::with_capacity(xs.len());
    let mut sum = 0.0;
    for (i, &x) in xs.iter().enumerate() {
        sum += x;
        if i >= w {
            sum -= xs[i - w];
        }
        out.push(sum / (i + 1).min(w) as f64);
    }
    out
}

/// Two-sided 97.5 % quantile of Student's t with `df` degrees of freedom (`df ≥ 1`; above 30 the
/// normal value 1.96).
pub fn t_975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        _ => 1.96,
    }
}

/// Mean of `xs` (NaN when empty).
pub fn mean(xs: &[f64]) -> f64 {
    if xs.is_empty() {
        f64::NAN
    } else {
        xs.iter().sum::<f64>() / xs.len() as f64
    }
}

/// Mean of `values` and the half-width of its 95 % confidence interval (0 for a single value).
pub fn mean_ci95(values: &[f64]) -> (f64, f64) {
    let n = values.len();
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, t_975(n - 1) * (var / n as f64).sqrt())
}

/// Per episode index: mean over runs and CI half-width of `curves` (runs × episodes; runs may
/// differ in length, an index uses the runs that reach it).
pub fn band(curves: &[Vec<f64>]) -> Vec<(f64, f64)> {
    let len = curves.iter().map(Vec::len).max().unwrap_or(0);
    (0..len)
        .map(|i| {
            let col: Vec<f64> = curves.iter().filter_map(|c| c.get(i).copied()).collect();
            mean_ci95(&col)
        })
        .collect()
}

/// First (0-based) index at which `xs` reaches `threshold`.
pub fn first_reaching(xs: &[f64], threshold: f64) -> Option<usize> {
    xs.iter().position(|&x| x >= threshold - 1e-12)
}

/// Mean of the last `n` entries (all of them when fewer).
pub fn tail_mean(xs: &[f64], n: usize) -> f64 {
    let tail = &xs[xs.len().saturating_sub(n)..];
    if tail.is_empty() {
        f64::NAN
    } else {
        tail.iter().sum::<f64>() / tail.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moving_average_matches_a_hand_computation() {
        let ma = moving_average(&[1.0, 0.0, 1.0, 1.0, 0.0], 2);
        assert_eq!(ma, vec![1.0, 0.5, 0.5, 1.0, 0.5]);
        assert_eq!(moving_average(&[], 10), Vec::<f64>::new());
    }

    #[test]
    fn ci_of_known_samples() {
        let (m, h) = mean_ci95(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12);
        // s = 1, n = 3: 4.303 / √3
        assert!((h - 4.303 / 3f64.sqrt()).abs() < 1e-9, "{h}");
        assert_eq!(mean_ci95(&[5.0]), (5.0, 0.0));
        assert!(mean_ci95(&[]).0.is_nan());
    }

    #[test]
    fn band_uses_the_runs_that_reach_an_index() {
        let b = band(&[vec![1.0, 1.0], vec![3.0]]);
        assert_eq!(b.len(), 2);
        assert!((b[0].0 - 2.0).abs() < 1e-12 && b[0].1 > 0.0);
        assert_eq!(b[1], (1.0, 0.0));
    }

    #[test]
    fn first_reaching_and_tail_mean() {
        assert_eq!(first_reaching(&[0.1, 0.85, 0.9, 0.95], 0.9), Some(2));
        assert_eq!(first_reaching(&[0.1, 0.2], 0.9), None);
        assert_eq!(tail_mean(&[0.0, 1.0, 1.0], 2), 1.0);
        assert_eq!(tail_mean(&[0.5], 50), 0.5);
    }
}
