//! The sampling sweep: path reuse as relight runs it by default (randomized quasi-Monte Carlo,
//! `sampling = "qmc"`, and `continuations = "auto"`), with quasi-Monte Carlo alone (one
//! continuation), and as the paper has it (plain Monte Carlo, `"mc"`, one continuation) at the
//! same N, several seeds each. Reported: the RMS error of B against N for each (charted, log-log)
//! and the slope of its least-squares line (plain Monte Carlo: -1/2), and the efficiency gains
//! `(MSE_mc T_mc) / (MSE_x T_x)` at each N of the default and of qmc alone, MSE and T each the
//! mean over seeds (and the MSE over frames).

use crate::charts::{write_chart, Chart, Series};
use crate::{err, Point};
use relight_engine::{Continuations, Sampling};
use std::path::Path;

/// The sweep's renders, in order: relight's default, qmc alone, plain Monte Carlo.
pub(crate) const SAMPLING_VARIANTS: [(Sampling, Continuations); 3] = [
    (Sampling::Qmc, Continuations::Auto),
    (Sampling::Qmc, Continuations::Walks(1)),
    (Sampling::Mc, Continuations::Walks(1)),
];

/// How the report, the log and the chart name a variant: `default`, `qmc` or `mc`.
pub(crate) fn label((sampling, continuations): (Sampling, Continuations)) -> &'static str {
    match (sampling, continuations) {
        (Sampling::Qmc, Continuations::Auto) => "default",
        (Sampling::Qmc, _) => "qmc",
        (Sampling::Mc, _) => "mc",
    }
}

/// The variant a point of the sweep is a render of.
fn label_of(point: &Point) -> &'static str {
    match (point.sampling, point.auto_continuations) {
        ("qmc", true) => "default",
        ("qmc", false) => "qmc",
        _ => "mc",
    }
}

/// Mean MSE (over seeds and frames) and mean trace seconds of variant `label` at `paths`.
fn mean_at(points: &[&Point], label: &str, paths: u64) -> Option<(f64, f64)> {
    let runs: Vec<&&Point> = points.iter().filter(|p| label_of(p) == label && p.paths == paths).collect();
    if runs.is_empty() {
        return None;
    }
    let mse = runs.iter().map(|p| p.mse.iter().sum::<f64>() / p.mse.len() as f64).sum::<f64>() / runs.len() as f64;
    let seconds = runs.iter().map(|p| p.trace_seconds).sum::<f64>() / runs.len() as f64;
    Some((mse, seconds))
}

/// Least-squares slope of `ln y` against `ln x`.
fn log_slope(points: &[(f64, f64)]) -> Option<f64> {
    let logs: Vec<(f64, f64)> = points.iter().filter(|(_, y)| *y > 0.0).map(|(x, y)| (x.ln(), y.ln())).collect();
    if logs.len() < 2 {
        return None;
    }
    let n = logs.len() as f64;
    let (mx, my) = (logs.iter().map(|p| p.0).sum::<f64>() / n, logs.iter().map(|p| p.1).sum::<f64>() / n);
    let sxx: f64 = logs.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = logs.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    Some(sxy / sxx)
}

/// The chart `fig6_sampling`, the summary's `sampling_*` entries and the report's paragraph.
pub(crate) fn report(
    points: &[Point],
    summary: &mut serde_json::Map<String, serde_json::Value>,
    out: &Path,
) -> Result<String, String> {
    let points: Vec<&Point> = points.iter().filter(|p| p.experiment == "sampling").collect();
    let mut all_paths: Vec<u64> = points.iter().map(|p| p.paths).collect();
    all_paths.sort_unstable();
    all_paths.dedup();
    let curve = |sampling: &str| -> Vec<(f64, f64)> {
        all_paths.iter().filter_map(|&n| mean_at(&points, sampling, n).map(|(mse, _)| (n as f64, mse.sqrt()))).collect()
    };
    let (default, qmc, mc) = (curve("default"), curve("qmc"), curve("mc"));
    let gains_of = |label: &str| -> Vec<(f64, f64)> {
        all_paths
            .iter()
            .filter_map(|&n| {
                let ((mx, tx), (mm, tm)) = (mean_at(&points, label, n)?, mean_at(&points, "mc", n)?);
                (mx > 0.0).then(|| (n as f64, (mm * tm) / (mx * tx)))
            })
            .collect()
    };
    let (gains_default, gains_qmc) = (gains_of("default"), gains_of("qmc"));
    let (slope_default, slope_qmc, slope_mc) = (log_slope(&default), log_slope(&qmc), log_slope(&mc));
    // The guide: 1/sqrt(N) through plain Monte Carlo's first point.
    let guide = mc.first().map_or(vec![], |&(n0, e0)| mc.iter().map(|&(n, _)| (n, e0 * (n0 / n).sqrt())).collect());
    let series = |label: &str, curve: &[(f64, f64)], slope| Series {
        label: format!("{label} (slope {})", fmt_slope(slope)),
        points: curve.to_vec(),
        dashed: false,
    };
    write_chart(
        &Chart {
            title: "Path reuse: RMS error of B against N".into(),
            x_label: "N (paths per position)".into(),
            y_label: "RMS error of B (W/m^2)".into(),
            log_x: true,
            log_y: true,
            series: vec![
                series("default: qmc, continuations auto", &default, slope_default),
                series("qmc, 1 continuation", &qmc, slope_qmc),
                series("mc, 1 continuation (the paper)", &mc, slope_mc),
                Series { label: "1/sqrt(N)".into(), points: guide, dashed: true },
            ],
            markers: vec![],
        },
        &out.join("fig6_sampling"),
    )
    .map_err(|e| err(out, e))?;
    summary.insert("sampling_rms_error_default".into(), serde_json::json!(default));
    summary.insert("sampling_rms_error_qmc".into(), serde_json::json!(qmc));
    summary.insert("sampling_rms_error_mc".into(), serde_json::json!(mc));
    summary.insert("sampling_slope_default".into(), serde_json::json!(slope_default));
    summary.insert("sampling_slope_qmc".into(), serde_json::json!(slope_qmc));
    summary.insert("sampling_slope_mc".into(), serde_json::json!(slope_mc));
    summary.insert("default_efficiency_gain".into(), serde_json::json!(gains_default));
    summary.insert("sampling_efficiency_gain".into(), serde_json::json!(gains_qmc));
    let chosen: Vec<String> = all_paths
        .iter()
        .map(|&n| {
            let mut used: Vec<u32> =
                points.iter().filter(|p| label_of(p) == "default" && p.paths == n).map(|p| p.continuations).collect();
            used.sort_unstable();
            used.dedup();
            format!("N = {n}: {used:?}")
        })
        .collect();
    let seeds = points.iter().filter(|p| label_of(p) == "mc" && p.paths == all_paths[0]).count();
    let table = |v: &[(f64, f64)]| v.iter().map(|(n, g)| format!("N = {n}: {g:.2}")).collect::<Vec<_>>().join(", ");
    Ok(format!(
        "- Sampling (path reuse, {seeds} seeds per N): RMS error slope against N, default **{}**, qmc alone **{}**, mc **{}** \
         (plain Monte Carlo: -0.5); efficiency gain over plain Monte Carlo reuse (the paper's estimator), \
         `(MSE_mc T_mc) / (MSE_x T_x)`, of relight's default (qmc, continuations auto: {}): **{}**; of qmc alone: {}. \
         ![](fig6_sampling.png)",
        fmt_slope(slope_default),
        fmt_slope(slope_qmc),
        fmt_slope(slope_mc),
        chosen.join(", "),
        table(&gains_default),
        table(&gains_qmc)
    ))
}

fn fmt_slope(slope: Option<f64>) -> String {
    slope.map_or("n/a".into(), |s| format!("{s:.3}"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_slope_of_a_power_law_is_its_exponent() {
        let points: Vec<(f64, f64)> = [100.0, 400.0, 1600.0].iter().map(|&n: &f64| (n, 3.0 * n.powf(-0.75))).collect();
        assert!((super::log_slope(&points).unwrap() + 0.75).abs() < 1e-12);
        assert_eq!(super::log_slope(&points[..1]), None);
    }
}
