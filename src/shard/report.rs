//! The report (`--report`) and plot (`--plot`) of a sharded run: each shard's result
//! carries its pass's statistics (global values, the same in every shard, and its own
//! points' histogram counts), `merge --key end` sums the histograms into the pass's
//! `end.json`, and `write` builds the one-machine report from the plan and those ends.
//! Floats travel as their bits, so the report prints the one-machine values exactly.

use super::{PassEndFile, ShardPlan};
use crate::config::Config;
use crate::report::{Histogram, PassReport, RunReport};
use pointsieve_core::ids::PointState;
use pointsieve_core::{Error, Result};
use pointsieve_io::Source;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// A pass's histogram with its edges as f64 bits.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct HistogramBits {
    /// Lower edge, f64 bits.
    pub lo_bits: u64,
    /// Upper edge, f64 bits.
    pub hi_bits: u64,
    /// Points per bin.
    pub counts: Vec<u64>,
    /// Points at or above the upper edge.
    pub overflow: u64,
}

/// What a pass reports beyond its removed count, as a shard's result and the merged
/// `end.json` carry it.
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct PassStats {
    /// The stage the detector named.
    pub stage: String,
    /// Points taking part at the start of the pass (the merged alive count).
    pub alive: u64,
    /// ε, m, σ, T and the Gaussian part of T, as f64 bits.
    pub bits: [u64; 5],
    /// The pass's warnings (from global values: every shard gives the same).
    pub warnings: Vec<String>,
    /// The histogram: a shard's own points in its result, every point once merged.
    pub histogram: Option<HistogramBits>,
}

impl PassStats {
    /// The statistics of a shard's pass report and warnings.
    pub fn of(pr: &PassReport, warnings: &[String]) -> PassStats {
        PassStats {
            stage: pr.stage.clone(),
            alive: pr.alive,
            bits: [
                pr.eps,
                pr.mean,
                pr.std_dev,
                pr.threshold,
                pr.gaussian_threshold,
            ]
            .map(f64::to_bits),
            warnings: warnings.to_vec(),
            histogram: pr.histogram.as_ref().map(|h| HistogramBits {
                lo_bits: h.lo.to_bits(),
                hi_bits: h.hi.to_bits(),
                counts: h.counts.clone(),
                overflow: h.overflow,
            }),
        }
    }

    /// Adds another shard's statistics of the same pass (its histogram counts); a
    /// shard whose global values differ is a stale or foreign file.
    pub fn add(&mut self, path: &Path, o: &PassStats) -> Result<()> {
        let same = self.stage == o.stage
            && self.alive == o.alive
            && self.bits == o.bits
            && self.warnings == o.warnings;
        let hist = match (&mut self.histogram, &o.histogram) {
            (None, None) => true,
            (Some(a), Some(b)) if a.lo_bits == b.lo_bits && a.hi_bits == b.hi_bits => {
                let n = a.counts.len() == b.counts.len();
                for (x, y) in a.counts.iter_mut().zip(&b.counts) {
                    *x += y;
                }
                a.overflow += b.overflow;
                n
            }
            _ => false,
        };
        if !(same && hist) {
            return Err(Error::bad(
                path,
                "reports the pass otherwise than shard 0 (a foreign or stale file)",
            ));
        }
        Ok(())
    }

    /// The pass's report (its costs, the chunks, points loaded, halo, lists computed,
    /// regions and seconds, are not gathered from the shards: 0).
    fn pass_report(&self, end: &PassEndFile) -> PassReport {
        let [eps, mean, std_dev, threshold, gaussian_threshold] = self.bits.map(f64::from_bits);
        PassReport {
            pass: end.pass,
            stage: self.stage.clone(),
            alive: self.alive,
            eps,
            mean,
            std_dev,
            threshold,
            gaussian_threshold,
            removed: end.removed,
            histogram: self.histogram.as_ref().map(|h| Histogram {
                lo: f64::from_bits(h.lo_bits),
                hi: f64::from_bits(h.hi_bits),
                counts: h.counts.clone(),
                overflow: h.overflow,
            }),
            ..PassReport::default()
        }
    }
}

/// Appends the statistics to a shard result's body.
pub fn encode(body: &mut Vec<u8>, stats: &PassStats) {
    let json = serde_json::to_vec(stats).expect("stats serialise");
    body.extend_from_slice(&(json.len() as u64).to_le_bytes());
    body.extend_from_slice(&json);
}

/// The statistics at the end of a shard result's body (`tail`: the bytes after the
/// records).
pub fn decode(path: &Path, tail: &[u8]) -> Result<PassStats> {
    let bad = || Error::bad(path, "truncated shard result (its statistics)");
    if tail.len() < 8 {
        return Err(bad());
    }
    let n = u64::from_le_bytes(tail[..8].try_into().expect("8 bytes")) as usize;
    if tail.len() != 8 + n {
        return Err(bad());
    }
    serde_json::from_slice(&tail[8..]).map_err(|e| Error::bad(path, format!("unreadable: {e}")))
}

/// What `write` wrote, for the report.
pub struct Written<'a> {
    /// Each output and its points.
    pub outputs: &'a [(PathBuf, u64)],
    /// The writers' notes.
    pub notes: &'a [String],
}

/// The run's report as `denoise` writes it, from the plan, the merged ends of every
/// pass, the final states and what `write` wrote. Its costs (seconds, stage seconds,
/// peak resident set, scratch and heap bytes, threads, chunks, grid cells, resolved
/// points, the passes' costs) are not gathered from the steps.
pub fn run_report(
    cfg: &Config,
    plan: &ShardPlan,
    inputs: &[Source],
    ends: &[PassEndFile],
    state: &[PointState],
    written: Written,
) -> Result<RunReport> {
    let mut r = RunReport::new(cfg, inputs, 1);
    for i in inputs {
        r.warnings.extend(i.warnings().iter().cloned());
        r.notes.extend(i.notes().iter().cloned());
    }
    r.participating = plan.participating;
    r.origin = plan.origin();
    for e in ends {
        let s = e.stats.as_ref().ok_or_else(|| {
            Error::Config(format!(
                "pass {}: its end has no statistics (merged by an older pointsieve): plan again",
                e.pass
            ))
        })?;
        r.passes.push(s.pass_report(e));
        r.warnings.extend(s.warnings.iter().cloned());
    }
    r.outputs = written.outputs.to_vec();
    r.notes.extend(written.notes.iter().cloned());
    r.removed = state.iter().filter(|s| s.removed_pass().is_some()).count() as u64;
    Ok(r)
}

/// The `--map` of a finished run, drawn as `denoise` draws it: every record of the
/// inputs (one more read) with its final state, about the plan's origin (the
/// coordinates a one-machine store holds; the counts do not depend on the order).
pub fn map_bytes(
    cfg: &Config,
    plan: &ShardPlan,
    inputs: &[Source],
    state: &[PointState],
    r: &RunReport,
    path: &Path,
    cx: &crate::run::RunContext,
) -> Result<Vec<u8>> {
    let origin = plan.origin();
    let hi = plan.hi_bits.map(f64::from_bits);
    let scratch = pointsieve_engine::scratch::Scratch::heap();
    let frame = crate::map::Frame::new(crate::pipeline::extent(origin, hi));
    let mut raster = crate::map::Raster::new(frame, &scratch)?;
    let mut base = 0u64;
    for inp in inputs {
        let rl = inp.record_len();
        inp.for_each_block(|first, block| {
            cx.cancel.check()?;
            for (k, rec) in block.chunks_exact(rl).enumerate() {
                let a = inp.xyz(rec);
                let p = [a[0] - origin[0], a[1] - origin[1], a[2] - origin[2]];
                raster.add(p, state[(base + first) as usize + k]);
            }
            Ok(())
        })?;
        base += inp.count();
    }
    let op = crate::plan::OutputPlan::make(cfg)?;
    let summary = crate::map::Summary::of(r, &op.inputs, cfg.params.method.name());
    let format = crate::map::Format::of(path)
        .ok_or_else(|| Error::Internal("--map format was not planned".into()))?;
    crate::map::render(&raster, &summary, format, path, &scratch)
}

/// The truth scores of a finished run of `passes` passes (`--truth-class`), as
/// `denoise` makes them: every record's class streamed from the inputs once more
/// against its final state (no label array is held).
pub fn truth(
    cfg: &Config,
    inputs: &[Source],
    state: &[PointState],
    passes: usize,
    cx: &crate::run::RunContext,
) -> Result<crate::report::Truth> {
    let mut c = crate::report::TruthCounts::new(passes);
    crate::pipeline::scan(inputs, crate::pipeline::Ignore::of(cfg), cx, |r| {
        c.add(cfg.truth_classes.contains(&r.class), state[r.id]);
    })?;
    Ok(c.truth())
}
