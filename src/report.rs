//! What a run reports: per-pass statistics, timings, memory, truth scores, and the
//! JSON report (`--report`). The schema is versioned; keys are stable.

use crate::config::{Config, Method, ShiftKind, ShiftRule, Smoother};
use pointsieve_core::ids::PointState;
pub use pointsieve_engine::report::{Histogram, PassReport};
use pointsieve_io::Source;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Version of the JSON report schema.
pub const SCHEMA_VERSION: u32 = 2;

/// Precision, recall and F1 of removed points against labelled noise.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Score {
    /// Removed and labelled noise.
    pub true_positives: u64,
    /// Removed but not labelled noise.
    pub false_positives: u64,
    /// Labelled noise that was kept.
    pub false_negatives: u64,
    /// TP / (TP + FP).
    pub precision: f64,
    /// TP / (TP + FN).
    pub recall: f64,
    /// Harmonic mean of precision and recall.
    pub f1: f64,
}

impl Score {
    fn from_counts(tp: u64, fp: u64, fn_: u64) -> Score {
        let p = if tp + fp == 0 {
            0.0
        } else {
            tp as f64 / (tp + fp) as f64
        };
        let r = if tp + fn_ == 0 {
            0.0
        } else {
            tp as f64 / (tp + fn_) as f64
        };
        Score {
            true_positives: tp,
            false_positives: fp,
            false_negatives: fn_,
            precision: p,
            recall: r,
            f1: if p + r == 0.0 {
                0.0
            } else {
                2.0 * p * r / (p + r)
            },
        }
    }
}

/// Truth scores, overall and cumulative after each pass.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Truth {
    /// Points labelled as noise.
    pub labelled: u64,
    /// Over all passes.
    pub overall: Score,
    /// Cumulative after pass 1, 2, …
    pub after_pass: Vec<Score>,
}

impl Truth {
    /// Scores a state array (pass number per removed point) against labels.
    pub fn score(truth: &[u8], state: &[PointState], passes: usize) -> Truth {
        let mut c = TruthCounts::new(passes);
        for (t, s) in truth.iter().zip(state) {
            c.add(*t != 0, *s);
        }
        c.truth()
    }
}

/// The counts truth scores are made of, gathered one point at a time (a sharded run's
/// `write` streams the labels from the inputs instead of holding them).
#[derive(Debug, Clone)]
pub struct TruthCounts {
    labelled: u64,
    /// Labelled and unlabelled points removed in pass p + 1.
    removed: Vec<(u64, u64)>,
}

impl TruthCounts {
    /// No point yet, for a run of `passes` passes.
    pub fn new(passes: usize) -> TruthCounts {
        TruthCounts {
            labelled: 0,
            removed: vec![(0, 0); passes.max(1)],
        }
    }

    /// Adds a point: whether it is labelled noise, and its final state.
    pub fn add(&mut self, labelled: bool, s: PointState) {
        self.labelled += labelled as u64;
        let pass = s.removed_pass().map_or(0, |r| r as usize);
        if let Some(c) = pass.checked_sub(1).and_then(|p| self.removed.get_mut(p)) {
            if labelled {
                c.0 += 1;
            } else {
                c.1 += 1;
            }
        }
    }

    /// The scores: overall and cumulative after each pass.
    pub fn truth(&self) -> Truth {
        let (mut tp, mut fp) = (0, 0);
        let after_pass: Vec<Score> = self
            .removed
            .iter()
            .map(|&(t, f)| {
                tp += t;
                fp += f;
                Score::from_counts(tp, fp, self.labelled - tp)
            })
            .collect();
        Truth {
            labelled: self.labelled,
            overall: after_pass.last().cloned().unwrap_or_default(),
            after_pass,
        }
    }
}

impl Truth {
    /// The warning to give instead of the scores when no point has a truth class:
    /// precision and recall of nothing labelled would print as a misleading 0.000.
    pub fn nothing_labelled(&self, classes: &[u8]) -> Option<String> {
        (self.labelled == 0).then(|| {
            let list: Vec<String> = classes.iter().map(|c| c.to_string()).collect();
            format!(
                "--truth-class {}: no point has these classes; precision and recall not computed",
                list.join(",")
            )
        })
    }
}

/// What the mixed-pixel test did (`docs/method.md` §6).
#[derive(Debug, Clone, Serialize)]
pub struct MixedPixels {
    /// Scan positions (stations) the points were judged from.
    pub stations: Vec<[f64; 3]>,
    /// Each station's estimated angular step in radians (null: too few points).
    pub steps: Vec<Option<f64>>,
    /// Points judged.
    pub judged: u64,
    /// Mixed pixels removed (before the first pass; counted in `removed`).
    pub removed: u64,
}

/// One input file as reported.
#[derive(Debug, Clone, Serialize)]
pub struct InputReport {
    /// Path.
    pub path: PathBuf,
    /// Records.
    pub points: u64,
    /// "LAS 1.4 format 8" and similar.
    pub format: String,
    /// E57 only: its scans, with the poses applied (absent for other formats).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scans: Option<Vec<ScanReport>>,
}

/// One scan of an E57 input as reported: its index is the `point_source_id` (LAS) or
/// `scan_index` (PLY) of its points in the outputs.
#[derive(Debug, Clone, Serialize)]
pub struct ScanReport {
    /// The scan's name.
    pub name: String,
    /// Valid points read.
    pub points: u64,
    /// Records skipped: no coordinates (the invalid-state fields).
    pub invalid: u64,
    /// Rotation as a unit quaternion [w, x, y, z].
    pub rotation: [f64; 4],
    /// Translation [x, y, z].
    pub translation: [f64; 3],
}

impl ScanReport {
    /// The scans of an input, if it has any (E57).
    pub fn of(src: &Source) -> Option<Vec<ScanReport>> {
        let Source::E57(e) = src else { return None };
        Some(
            e.scans
                .iter()
                .map(|s| ScanReport {
                    name: s.name.clone(),
                    points: s.points(),
                    invalid: s.invalid,
                    rotation: s.rotation,
                    translation: s.translation,
                })
                .collect(),
        )
    }
}

/// The whole run, as written to `--report`.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    /// Report schema version.
    pub schema_version: u32,
    /// pointsieve version.
    pub tool_version: String,
    /// Inputs.
    pub inputs: Vec<InputReport>,
    /// Parameters as used.
    pub parameters: serde_json::Value,
    /// Worker threads.
    pub threads: usize,
    /// Memory budget in bytes.
    pub memory_budget_bytes: u64,
    /// Records in all inputs.
    pub points: u64,
    /// Points that took part (not ignored class, not withheld).
    pub participating: u64,
    /// Points removed (flagged) over all passes.
    pub removed: u64,
    /// Global origin (minimum corner) the arithmetic is done about.
    pub origin: [f64; 3],
    /// Per-pass statistics.
    pub passes: Vec<PassReport>,
    /// Core points per chunk the plan aimed at.
    pub chunk_target: u64,
    /// Chunks in the plan.
    pub chunks: usize,
    /// Cells of the binning grid.
    pub grid_cells: usize,
    /// Core points whose k-NN (or radius count) a chunk could not certify, recomputed by
    /// an exact search.
    pub resolved: u64,
    /// Seconds per stage (ingest, bin, passes, write).
    pub stage_seconds: Vec<(String, f64)>,
    /// Wall time.
    pub seconds: f64,
    /// Peak resident set (VmHWM) in bytes, if known.
    pub peak_rss_bytes: Option<u64>,
    /// The most bytes of scratch files that existed at once (the stdin spool included):
    /// the free disk the run needed beside its outputs.
    pub scratch_peak_bytes: u64,
    /// Bytes of per-point arrays kept on the heap (charged to the budget's heap share).
    pub heap_arrays_bytes: u64,
    /// Outputs (path, points written).
    pub outputs: Vec<(PathBuf, u64)>,
    /// Truth scores when `--truth-class` was given.
    pub truth: Option<Truth>,
    /// The mixed-pixel test, when some point had a scan position (`docs/method.md` §6).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mixed_pixels: Option<MixedPixels>,
    /// Warnings (degenerate input and the like).
    pub warnings: Vec<String>,
    /// Notes on the outputs (conversions, dropped faces).
    pub notes: Vec<String>,
    /// The linear unit of the coordinates from the inputs' CRS, for the lines printed
    /// and the map's scale bar; in the JSON `coordinate_unit` ("metre", "US survey
    /// foot"), null without a CRS or when the inputs disagree.
    #[serde(rename = "coordinate_unit")]
    pub unit: crate::units::LinearUnit,
}

impl RunReport {
    /// An empty report for a run about to start.
    pub fn new(cfg: &Config, inputs: &[Source], threads: usize) -> RunReport {
        let p = &cfg.params;
        // Each method reports its own parameters (a radius run has no λ).
        let mut parameters = match &p.method {
            Method::Shift(s) => serde_json::json!({
                "k": s.k, "lambda": s.lambda, "mu": s.mu, "iterations": s.iterations,
                "sigma": s.sigma,
                "shift": match s.shift { ShiftKind::Normal => "normal", ShiftKind::Full => "full" },
                "smoother": match s.smoother { Smoother::Taubin => "taubin", Smoother::Laplacian => "laplacian" },
                "threshold": match s.rule { ShiftRule::Paper => "paper", ShiftRule::Adaptive { .. } => "adaptive" },
                "eps_floor": match s.rule { ShiftRule::Paper => None, ShiftRule::Adaptive { eps_floor, .. } => Some(eps_floor) },
                "clusters": matches!(s.rule, ShiftRule::Adaptive { clusters: true, .. }),
            }),
            Method::Sor(s) => serde_json::json!({ "k": s.k, "sigma": s.sigma }),
            Method::Radius(r) => serde_json::json!({
                "radius": r.radius, "min_neighbours": r.min_neighbours,
            }),
        };
        let common = serde_json::json!({
            "method": p.method.name(),
            "passes": p.passes,
            "mode": cfg.output.mode.name(),
            "class": cfg.output.class,
            "ignore_classes": cfg.ignore_classes, "include_withheld": cfg.include_withheld,
            "truth_classes": cfg.truth_classes,
        });
        if let (Some(m), Some(c)) = (parameters.as_object_mut(), common.as_object()) {
            m.extend(c.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        RunReport {
            schema_version: SCHEMA_VERSION,
            tool_version: env!("CARGO_PKG_VERSION").to_string(),
            inputs: inputs
                .iter()
                .map(|i| InputReport {
                    path: i.path().to_path_buf(),
                    points: i.count(),
                    format: i.describe(),
                    scans: ScanReport::of(i),
                })
                .collect(),
            parameters,
            threads,
            memory_budget_bytes: cfg.memory,
            points: inputs.iter().map(|i| i.count()).sum(),
            participating: 0,
            removed: 0,
            origin: [0.0; 3],
            passes: Vec::new(),
            chunk_target: 0,
            chunks: 0,
            grid_cells: 0,
            resolved: 0,
            stage_seconds: Vec::new(),
            seconds: 0.0,
            peak_rss_bytes: None,
            scratch_peak_bytes: 0,
            heap_arrays_bytes: 0,
            outputs: Vec::new(),
            truth: None,
            mixed_pixels: None,
            warnings: Vec::new(),
            notes: Vec::new(),
            unit: crate::units::LinearUnit::of_inputs(inputs),
        }
    }

    /// Records the time of a stage that started at `t`.
    pub fn stage(&mut self, name: &str, t: Instant) {
        self.stage_seconds
            .push((name.to_string(), t.elapsed().as_secs_f64()));
    }

    /// The one-line summary printed at the end of a run.
    pub fn summary(&self) -> String {
        let pct = if self.points == 0 {
            0.0
        } else {
            100.0 * self.removed as f64 / self.points as f64
        };
        // "stages": the adaptive rule's cluster pass and plane rounds are passes of the
        // engine but not the `--passes` a user asked for.
        let n = self.passes.len();
        format!(
            "removed {} of {} points ({pct:.2}%) in {n} stage{}, {:.2}s",
            self.removed,
            self.points,
            if n == 1 { "" } else { "s" },
            self.seconds
        )
    }

    /// One line for a pass: what its stage measured, in the coordinates' unit where the
    /// number is a length, and the rule that set its threshold.
    pub fn stage_line(&self, p: &PassReport) -> String {
        let u = match self.unit.symbol() {
            "" => String::new(),
            s => format!(" {s}"),
        };
        let head = format!("pass {} ({}): {} points", p.pass, p.stage, p.alive);
        let tail = format!("removed {} ({:.2}s)", p.removed, p.seconds);
        let measured = if p.stage == "clusters" {
            format!("ε {:.4}{u}; detached clusters removed whole", p.eps)
        } else if p.stage.starts_with("shift") {
            let rule = threshold_rule(p);
            format!(
                "ε {:.4}{u}, shifts m {:.5}{u} σ {:.5}{u}, T {:.5}{u} ({rule})",
                p.eps, p.mean, p.std_dev, p.threshold
            )
        } else if p.stage == "plane" {
            format!(
                "distance off the plane of the 32 nearest over their spread: m {:.3} σ {:.3}, T {}",
                p.mean,
                p.std_dev,
                threshold_rule(p)
            )
        } else if p.stage == "sor" {
            format!(
                "mean k-NN distance m {:.5}{u} σ {:.5}{u}, T {:.5}{u} ({})",
                p.mean,
                p.std_dev,
                p.threshold,
                threshold_rule(p)
            )
        } else if p.stage == "radius" {
            format!("fewer than {} neighbours within the radius", p.threshold)
        } else {
            format!("m {:.5}, σ {:.5}, T {:.5}", p.mean, p.std_dev, p.threshold)
        };
        format!("{head}, {measured}, {tail}")
    }

    /// Where the run's files went, one line each (outputs with their point counts).
    pub fn written_lines(&self, cfg: &Config) -> Vec<String> {
        let mut v: Vec<String> = self
            .outputs
            .iter()
            .map(|(p, n)| {
                if p.as_os_str() == crate::stdin::DASH {
                    format!("wrote {n} points to standard output")
                } else {
                    format!("wrote {n} points to {}", p.display())
                }
            })
            .collect();
        for (what, path) in [
            ("report", &cfg.report),
            ("plot", &cfg.plot),
            ("map", &cfg.map),
        ] {
            if let Some(p) = path {
                v.push(format!("wrote the {what} to {}", p.display()));
            }
        }
        v
    }
}

/// The rule that set a pass's threshold, as its line and its plot say it.
pub fn threshold_rule(p: &PassReport) -> String {
    if p.stage == "plane" {
        format!("{} (fixed ratio)", p.threshold)
    } else if p.stage == "radius" {
        "the minimum neighbour count".into()
    } else if p.stage.starts_with("shift") && p.threshold > p.gaussian_threshold {
        // The coordinate step's floor is inside the Gaussian part; only the adaptive
        // rule's a·ε lifts T above it.
        format!("the ε floor a·ε (m + c·σ = {:.5})", p.gaussian_threshold)
    } else {
        "m + c·σ".into()
    }
}

/// Peak resident set size of this process (VmHWM), Linux only.
pub fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Draws the paper's Figures 1–2 for every pass: the histogram of scores (log count
/// axis, since the outlier tail is what matters), the fitted Gaussian and the threshold.
/// Returns the SVG text; `path` names the plot in errors.
pub fn plot_svg(path: &std::path::Path, report: &RunReport) -> crate::Result<String> {
    use plotters::prelude::*;
    let mut svg = String::new();
    let passes: Vec<&PassReport> = report
        .passes
        .iter()
        .filter(|p| p.histogram.is_some())
        .collect();
    let rows = passes.len().max(1) as u32;
    let err = |e: String| crate::Error::io(path, std::io::Error::other(e));
    {
        let root = SVGBackend::with_string(&mut svg, (900, 320 * rows)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let panels = root.split_evenly((rows as usize, 1));
        for (p, area) in passes.iter().zip(panels.iter()) {
            let h = p.histogram.as_ref().expect("filtered");
            let n = h.counts.len();
            let w = (h.hi - h.lo) / n as f64;
            let total: u64 = h.counts.iter().sum::<u64>() + h.overflow;
            let ymax = h.counts.iter().copied().max().unwrap_or(1).max(1) as f64 * 2.0;
            let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "pass {} ({}): {} points, m = {:.4}, σ = {:.4}, T = {:.4}, removed {} ({} beyond the axis)",
                    p.pass, p.stage, p.alive, p.mean, p.std_dev, p.threshold, p.removed, h.overflow
                ),
                ("sans-serif", 16),
            )
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(h.lo..h.hi, (0.5f64..ymax).log_scale())
            .map_err(|e| err(e.to_string()))?;
            chart
                .configure_mesh()
                .x_desc(if p.stage == "plane" {
                    "z: distance off the plane of the 32 nearest / their spread"
                } else {
                    "score (shift along the normal, or mean k-NN distance)"
                })
                .y_desc("points per bin")
                .draw()
                .map_err(|e| err(e.to_string()))?;
            chart
                .draw_series(
                    h.counts
                        .iter()
                        .enumerate()
                        .filter(|(_, c)| **c > 0)
                        .map(|(i, &c)| {
                            let x0 = h.lo + i as f64 * w;
                            Rectangle::new([(x0, 0.5), (x0 + w, c as f64)], BLUE.mix(0.5).filled())
                        }),
                )
                .map_err(|e| err(e.to_string()))?
                .label("histogram")
                .legend(|(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 10, y + 5)], BLUE.mix(0.5).filled())
                });
            if p.std_dev > 0.0 {
                let g = |x: f64| {
                    let z = (x - p.mean) / p.std_dev;
                    total as f64 * w * (-0.5 * z * z).exp()
                        / (p.std_dev * (2.0 * std::f64::consts::PI).sqrt())
                };
                chart
                    .draw_series(LineSeries::new(
                        (0..=400)
                            .map(|i| h.lo + (h.hi - h.lo) * i as f64 / 400.0)
                            .map(|x| (x, g(x).max(0.5))),
                        RED.stroke_width(2),
                    ))
                    .map_err(|e| err(e.to_string()))?
                    .label("fitted Gaussian")
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
            }
            chart
                .draw_series(LineSeries::new(
                    vec![(p.threshold, 0.5), (p.threshold, ymax)],
                    BLACK.stroke_width(2),
                ))
                .map_err(|e| err(e.to_string()))?
                .label(format!("threshold T = {}", threshold_rule(p)))
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLACK));
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(svg)
}
