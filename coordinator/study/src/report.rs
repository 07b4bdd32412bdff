//! A study's outputs: `points.json` and `points.csv` (every render), the charts (1)-(7),
//! `summary.json` (the speed-ups they show) and `report.md` (the same in words, and the log).

use crate::charts::{write_chart, Chart, Series};
use crate::{Failure, LongFile, Point, Study, StudyFile};
use std::path::Path;

/// What the charts found, as `summary.json` keys and `report.md` lines.
struct Findings {
    summary: serde_json::Map<String, serde_json::Value>,
    report: Vec<String>,
}

impl Findings {
    fn note(&mut self, key: &str, value: serde_json::Value) {
        self.summary.insert(key.into(), value);
    }
}

fn write_file(out: &Path, name: &str, text: String) -> Result<(), Failure> {
    std::fs::write(out.join(name), text).map_err(|e| Failure::Other(format!("{}: {e}", out.join(name).display())))
}

fn chart(chart: &Chart, out: &Path, name: &str) -> Result<(), Failure> {
    write_chart(chart, &out.join(name)).map_err(Failure::Other)
}

impl Study {
    /// Writes every output of the study into its folder.
    pub(crate) fn write(&self, file: &StudyFile) -> Result<(), Failure> {
        let out = &self.out;
        write_file(out, "points.json", serde_json::to_string_pretty(&self.points).expect("points serialise"))?;
        write_file(out, "points.csv", self.points_csv())?;
        let mut findings =
            Findings { summary: serde_json::Map::new(), report: vec!["## Measured".into(), String::new()] };
        for &frame in &file.frames {
            self.chart_time_vs_mse(frame, &mut findings)?;
        }
        self.chart_mse_per_frame(&mut findings)?;
        if !file.n_values.is_empty() {
            self.chart_speedup_vs_n(&file.n_values, &mut findings)?;
        }
        if self.points.iter().any(|p| p.experiment == "spread") {
            self.chart_speedup_vs_spread(&file.spreads, file.spread_mode == crate::SpreadMode::Along, &mut findings)?;
        }
        if let Some(long) = &file.long {
            self.chart_long(long, &mut findings)?;
        }
        if !file.windows.is_empty() {
            self.chart_windows(&file.windows, &mut findings)?;
        }
        if !file.sampling_paths.is_empty() {
            let paragraph =
                crate::sampling::report(&self.points, &mut findings.summary, out).map_err(Failure::Other)?;
            findings.report.push(paragraph);
        }
        let Findings { summary, mut report } = findings;
        report.push(String::new());
        report.extend(self.log.iter().map(|l| format!("- {l}")));
        write_file(out, "summary.json", serde_json::to_string_pretty(&summary).expect("serialises"))?;
        write_file(out, "report.md", report.join("\n") + "\n")
    }

    fn points_csv(&self) -> String {
        let mut csv = String::from(
            "experiment,method,window,n,spread,paths,seed,frame,mse,trace_seconds,rays_nearest,rays_shadow,sampling,continuations\n",
        );
        for p in &self.points {
            for (k, m) in p.mse.iter().enumerate() {
                csv.push_str(&format!(
                    "{},{},{},{},{},{},{},{},{:e},{},{},{},{},{}\n",
                    p.experiment,
                    p.method,
                    p.window.map_or(String::new(), |w| w.to_string()),
                    p.n,
                    p.spread,
                    p.paths,
                    p.seed,
                    k + 1,
                    m,
                    p.trace_seconds,
                    p.rays_nearest,
                    p.rays_shadow,
                    p.sampling,
                    p.continuations
                ));
            }
        }
        csv
    }

    /// Frames (light positions) of the study's job.
    fn frames(&self) -> usize {
        self.light.poses.len()
    }

    /// The mean path length `l` measured by the classical renders.
    fn path_length(&self) -> f64 {
        self.points.iter().find(|p| p.method == "classical").map_or(1.0, |p| p.mean_path_length)
    }

    /// Chart 1: time vs MSE for one (1-based) frame, the paper's Fig. 2.
    fn chart_time_vs_mse(&self, frame: usize, findings: &mut Findings) -> Result<(), Failure> {
        let n = self.frames();
        let k = frame.saturating_sub(1).min(n - 1);
        let series = ["classical", "reuse"]
            .iter()
            .map(|m| Series {
                label: m.to_string(),
                points: sorted(
                    self.points
                        .iter()
                        .filter(|p| p.experiment == "sweep" && p.method == *m)
                        .map(|p| (p.trace_seconds, p.mse[k]))
                        .collect(),
                ),
                dashed: false,
            })
            .collect();
        let name = format!("fig1_time_vs_mse_frame{:02}", k + 1);
        let time_vs_mse = Chart {
            title: format!("Time vs MSE, frame {} of {n}", k + 1),
            x_label: "trace seconds".into(),
            y_label: "MSE of B (W/m^2)^2".into(),
            log_x: true,
            log_y: true,
            series,
            markers: vec![],
        };
        chart(&time_vs_mse, &self.out, &name)?;
        let s = self.speedup("sweep", |_| true, k, ("reuse", None));
        findings.note(&format!("speedup_frame_{}", k + 1), serde_json::json!(s));
        findings.report.push(format!(
            "- Frame {} of {n}: equal-error speed-up of reuse over classical **{}**. ![]({name}.png)",
            k + 1,
            fmt(s)
        ));
        Ok(())
    }

    /// Chart 2: MSE per frame at equal time (each method's MSE scaled to 1 s of tracing), and
    /// the measured speed-ups against the paper's (8).
    fn chart_mse_per_frame(&self, findings: &mut Findings) -> Result<(), Failure> {
        let n = self.frames();
        let per_frame = |m: &str| -> Vec<(f64, f64)> {
            let pts: Vec<&Point> = self.points.iter().filter(|p| p.experiment == "sweep" && p.method == m).collect();
            (0..n)
                .map(|k| {
                    let v: Vec<f64> = pts.iter().map(|p| p.mse[k] * p.trace_seconds).collect();
                    ((k + 1) as f64, v.iter().sum::<f64>() / v.len().max(1) as f64)
                })
                .collect()
        };
        let mse_per_frame = Chart {
            title: "MSE per frame at equal time (1 s of tracing)".into(),
            x_label: "frame".into(),
            y_label: "MSE x trace seconds".into(),
            log_x: false,
            log_y: true,
            series: vec![
                Series { label: "classical".into(), points: per_frame("classical"), dashed: false },
                Series { label: "reuse".into(), points: per_frame("reuse"), dashed: false },
            ],
            markers: vec![],
        };
        chart(&mse_per_frame, &self.out, "fig2_mse_per_frame")?;
        let l = self.path_length();
        let all = self.mean_speedup("sweep", |_| true, n, ("reuse", None));
        let middle = self.speedup("sweep", |_| true, n / 2, ("reuse", None));
        let ends = [
            self.speedup("sweep", |_| true, 0, ("reuse", None)),
            self.speedup("sweep", |_| true, n - 1, ("reuse", None)),
        ];
        let expected = l * n as f64 / (l + n as f64 - 1.0);
        findings.note("mean_path_length", serde_json::json!(l));
        findings.note("expected_speedup_eq8", serde_json::json!(expected));
        findings.note("speedup_mean_over_frames", serde_json::json!(all));
        findings.note("speedup_middle_frame", serde_json::json!(middle));
        findings.note("speedup_end_frames", serde_json::json!(ends));
        findings.report.push(format!(
            "- n = {n}, measured l = {l:.2}: expected speed-up (8) `l n / (l + n - 1)` = **{expected:.2}**; measured equal-error speed-up, mean over frames **{}**, middle frame ({}) **{}**, end frames (1, {n}) **{}** / **{}**. ![](fig2_mse_per_frame.png)",
            fmt(all), n / 2 + 1, fmt(middle), fmt(ends[0]), fmt(ends[1])
        ));
        Ok(())
    }

    /// Chart 3: equal-error speed-up vs the number of positions, against (8).
    fn chart_speedup_vs_n(&self, n_values: &[usize], findings: &mut Findings) -> Result<(), Failure> {
        let (n, l) = (self.frames(), self.path_length());
        let measured: Vec<(f64, f64)> = n_values
            .iter()
            .filter_map(|&nn| {
                let nn = nn.min(n).max(1);
                self.mean_speedup("n", |p| p.n == nn, nn, ("reuse", None)).map(|s| (nn as f64, s))
            })
            .collect();
        let theory: Vec<(f64, f64)> =
            n_values.iter().map(|&nn| (nn as f64, l * nn as f64 / (l + nn as f64 - 1.0))).collect();
        findings.note("speedup_vs_n", serde_json::json!(measured));
        let speedup_vs_n = Chart {
            title: "Equal-error speed-up vs number of positions".into(),
            x_label: "n (positions)".into(),
            y_label: "speed-up over classical".into(),
            log_x: true,
            log_y: false,
            series: vec![
                Series { label: "measured".into(), points: measured.clone(), dashed: false },
                Series { label: "(8): l n / (l + n - 1)".into(), points: theory, dashed: true },
            ],
            markers: vec![],
        };
        chart(&speedup_vs_n, &self.out, "fig3_speedup_vs_n")?;
        findings
            .report
            .push(format!("- Speed-up vs n (mean over frames): {} ![](fig3_speedup_vs_n.png)", table(&measured)));
        Ok(())
    }

    /// Chart 4: speed-up vs how far apart the positions are, and where reuse stops paying.
    /// `along`: the spreads are shares of the job's walk (`spread_mode = "along"`).
    fn chart_speedup_vs_spread(&self, spreads: &[f64], along: bool, findings: &mut Findings) -> Result<(), Failure> {
        let n = self.frames();
        let measured: Vec<(f64, f64)> = spreads
            .iter()
            .filter_map(|&s| self.mean_speedup("spread", |p| p.spread == s, n, ("reuse", None)).map(|v| (s, v)))
            .collect();
        let crossing = measured.windows(2).find(|w| w[0].1 >= 1.0 && w[1].1 < 1.0).map(|w| {
            let t = (w[0].1 - 1.0) / (w[0].1 - w[1].1);
            w[0].0 * (w[1].0 / w[0].0).powf(t)
        });
        let auto: Vec<(f64, f64)> = spreads
            .iter()
            .filter_map(|&s| self.mean_speedup("spread", |p| p.spread == s, n, ("auto", None)).map(|v| (s, v)))
            .collect();
        findings.note("speedup_vs_spread", serde_json::json!(measured));
        findings.note("auto_speedup_vs_spread", serde_json::json!(auto));
        findings.note("reuse_stops_paying_at_spread", serde_json::json!(crossing));
        let markers = crossing.map(|c| vec![(c, format!("reuse stops paying (x{c:.1})"))]).unwrap_or_default();
        let break_even = measured.iter().map(|(x, _)| (*x, 1.0)).collect();
        let speedup_vs_spread = Chart {
            title: "Speed-up vs spread of the light positions".into(),
            x_label: match along {
                true => "spread (the share of the job's walk the positions cover)".into(),
                false => "spread (x the job's positions about their centre)".into(),
            },
            y_label: "speed-up over classical".into(),
            log_x: true,
            log_y: true,
            series: vec![
                Series { label: "full reuse".into(), points: measured.clone(), dashed: false },
                Series { label: "auto".into(), points: auto.clone(), dashed: false },
                Series { label: "break-even".into(), points: break_even, dashed: true },
            ],
            markers,
        };
        chart(&speedup_vs_spread, &self.out, "fig4_speedup_vs_spread")?;
        findings.report.push(format!(
            "- Speed-up vs spread: full reuse {}, auto {}; reuse stops paying at spread x{}. ![](fig4_speedup_vs_spread.png)",
            table(&measured),
            table(&auto),
            crossing.map_or("(not reached)".into(), |c| format!("{c:.2}"))
        ));
        Ok(())
    }

    /// Chart 5 and its lines: per n, the speed-up over classical of full reuse, each window and
    /// `auto` (with what it chose), and auto against the best of classical and the fixed choices.
    fn chart_long(&self, long: &LongFile, findings: &mut Findings) -> Result<(), Failure> {
        let series_for = |variant: (&str, Option<u32>), label: String| Series {
            label,
            points: long
                .frames
                .iter()
                .filter_map(|&nn| self.mean_speedup("long", |p| p.n == nn, nn, variant).map(|s| (nn as f64, s)))
                .collect(),
            dashed: false,
        };
        let mut fixed = vec![series_for(("reuse", None), "full reuse".into())];
        fixed.extend(long.windows().into_iter().map(|w| series_for(("reuse", Some(w)), format!("W = {w}"))));
        let auto = series_for(("auto", None), "auto".into());
        for series in &fixed {
            findings.report.push(format!(
                "- Long animations, speed-up over classical, {}: {}",
                series.label,
                table(&series.points)
            ));
        }
        findings.note("long_full", serde_json::json!(fixed[0].points));
        let windows: Vec<_> = fixed[1..].iter().map(|s| (s.label.clone(), s.points.clone())).collect();
        findings.note("long_windows", serde_json::json!(windows));
        findings.note("long_auto", serde_json::json!(auto.points));
        let against_best = self.auto_against_best(&fixed, &auto.points, findings);
        findings.note("long_auto_over_best", serde_json::json!(against_best));
        let classical = Series {
            label: "classical".into(),
            points: long.frames.iter().map(|&nn| (nn as f64, 1.0)).collect(),
            dashed: true,
        };
        let mut series = fixed;
        series.push(Series { label: "auto".into(), points: auto.points, dashed: false });
        series.push(classical);
        findings.report.push("![](fig5_windowed.png)".into());
        let chart5 = Chart {
            title: "Long animations: windows, full reuse and auto vs classical".into(),
            x_label: "n (frames)".into(),
            y_label: "speed-up over classical".into(),
            log_x: true,
            log_y: true,
            series,
            markers: vec![],
        };
        chart(&chart5, &self.out, "fig5_windowed")
    }

    /// Chart 7: the windows sweep, MSE per frame at equal time (`MSE x T`, mean over seeds) for
    /// classical, full reuse, each window and `auto`; each one's equal-time speed-up over
    /// classical (mean over frames of the per-frame median over seeds), and auto against the best.
    fn chart_windows(&self, windows: &[u32], findings: &mut Findings) -> Result<(), Failure> {
        let n = self.frames();
        let mut variants =
            vec![("classical", None, "classical".to_string()), ("reuse", None, "full reuse".to_string())];
        variants.extend(windows.iter().map(|&w| ("reuse", Some(w), format!("W = {w}"))));
        variants.push(("auto", None, "auto".to_string()));
        let per_frame = |method: &str, window: Option<u32>| -> Vec<(f64, f64)> {
            let pts: Vec<&Point> = self
                .points
                .iter()
                .filter(|p| p.experiment == "windows" && p.method == method && p.window == window)
                .collect();
            (0..n)
                .map(|k| {
                    let v: Vec<f64> = pts.iter().map(|p| p.mse[k] * p.trace_seconds).collect();
                    ((k + 1) as f64, v.iter().sum::<f64>() / v.len().max(1) as f64)
                })
                .collect()
        };
        let series = variants
            .iter()
            .map(|(m, w, label)| Series { label: label.clone(), points: per_frame(m, *w), dashed: *m == "classical" })
            .collect();
        let mut gains = vec![];
        for (m, w, label) in &variants[1..] {
            let gain = self.mean_speedup("windows", |_| true, n, (m, *w));
            gains.push((label.clone(), gain));
        }
        let fixed_best = gains[..gains.len() - 1]
            .iter()
            .filter_map(|(label, g)| g.map(|g| (label.clone(), g)))
            .fold(("classical".to_string(), 1.0), |best, (label, g)| if g > best.1 { (label, g) } else { best });
        let auto = gains.last().and_then(|g| g.1);
        let chosen: Vec<String> = self
            .points
            .iter()
            .filter(|p| p.experiment == "windows" && p.method == "auto")
            .map(|p| p.chosen.clone().unwrap_or_default())
            .collect();
        findings.note("windows_speedup", serde_json::json!(gains));
        findings.note("windows_best_fixed", serde_json::json!(fixed_best));
        findings.note("windows_auto_chose", serde_json::json!(chosen));
        findings.note("windows_auto_over_best", serde_json::json!(auto.map(|a| a / fixed_best.1)));
        let chart7 = Chart {
            title: "MSE per frame at equal time: classical, full reuse, windows, auto".into(),
            x_label: "frame".into(),
            y_label: "MSE x trace seconds".into(),
            log_x: false,
            log_y: true,
            series,
            markers: vec![],
        };
        chart(&chart7, &self.out, "fig7_windows_per_frame")?;
        let listed: Vec<String> = gains.iter().map(|(label, g)| format!("{label} {}", fmt(*g))).collect();
        findings.report.push(format!(
            "- Windows on the job's light, equal-time speed-up over classical (mean over frames): {}; best fixed choice **{}** ({:.2}); auto chose **{}**, auto / best **{}**, auto / classical **{}**. ![](fig7_windows_per_frame.png)",
            listed.join(", "),
            fixed_best.0,
            fixed_best.1,
            chosen.join(", "),
            fmt(auto.map(|a| a / fixed_best.1)),
            fmt(auto)
        ));
        Ok(())
    }

    /// Per n, auto's speed-up over the best of classical (1) and the fixed choices, with what
    /// it chose, as report lines; the ratios.
    fn auto_against_best(&self, fixed: &[Series], auto: &[(f64, f64)], findings: &mut Findings) -> Vec<(f64, f64)> {
        let mut against_best = vec![];
        for &(nn, gain) in auto {
            let best =
                fixed.iter().filter_map(|s| s.points.iter().find(|p| p.0 == nn)).map(|p| p.1).fold(1.0, f64::max);
            let chosen =
                self.points.iter().find(|p| p.experiment == "long" && p.method == "auto" && p.n == nn as usize);
            let chosen = chosen.and_then(|p| p.chosen.clone()).unwrap_or_default();
            against_best.push((nn, gain / best));
            findings.report.push(format!(
                "- Long animation n = {nn}: auto chose **{chosen}**, speed-up {gain:.2}; best of classical, full and the windows {best:.2}; auto / best **{:.2}**",
                gain / best
            ));
        }
        against_best
    }
}

fn sorted(mut points: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    points
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |v| format!("{v:.2}"))
}

fn table(points: &[(f64, f64)]) -> String {
    points.iter().map(|(x, y)| format!("{x}: {y:.2}")).collect::<Vec<_>>().join(", ")
}
