//! `write`: the outputs of a finished sharded run through the one-machine output code,
//! and (without `--input`) what covers every output: the report, the plot, the map, the
//! truth scores and each `.vpc` over the outputs.

use super::*;

/// The last pass of a finished run.
fn last_pass(shared: &Path, plan: &ShardPlan) -> Result<usize> {
    let mut p = 1;
    loop {
        match read_end(shared, plan, p)? {
            Some(e) if e.next => p += 1,
            Some(_) => return Ok(p),
            None => {
                return Err(Error::Config(format!(
                    "the run has not finished: pass {p} has not ended (merge --pass {p} --key end)"
                )));
            }
        }
    }
}

/// What `write` wrote.
#[derive(Debug, Clone)]
pub struct WriteSummary {
    /// Each output and its points.
    pub outputs: Vec<(PathBuf, u64)>,
    /// The truth scores, with `--truth-class` (as `denoise` prints them).
    pub truth: Option<crate::report::Truth>,
}

/// `pointsieve write SHARED [--input j]`: writes the outputs (all of them, or input j's)
/// from the final states through the same output code as `denoise`, staged and then
/// committed together; without `--input`, also what covers every output when the run
/// asks for it: the report, the plot, the map, the truth scores and each `.vpc` over
/// the outputs (`--input` is refused then).
pub fn write(
    cfg: &Config,
    shared: &Path,
    plan: &ShardPlan,
    input: Option<usize>,
    cx: &RunContext,
) -> Result<WriteSummary> {
    let op = OutputPlan::make(cfg)?;
    if op.outputs.len() != plan.outputs.len() {
        return Err(Error::Internal("the outputs differ from the plan's".into()));
    }
    if let Some(j) = input {
        if j >= plan.inputs.len() {
            return Err(Error::Config(format!(
                "--input {j}: the plan has inputs 0 to {}",
                plan.inputs.len() - 1
            )));
        }
        if reports(cfg, &op) {
            return Err(Error::Config(format!(
                "--input {j}: the run writes what covers every output (a report, a plot, a map, truth scores or a .vpc over the outputs): run write without --input"
            )));
        }
    }
    let last = last_pass(shared, plan)?;
    let map = map_states(shared, plan, last)?;
    let state: Vec<PointState> = map[HEADER..map.len() - TRAILER]
        .iter()
        .map(|&b| PointState::from_byte(b))
        .collect();
    let score = if cfg.output.mode == Mode::Score {
        last_scores(shared, plan, last)?
    } else {
        Vec::new()
    };
    let inputs: Vec<Source> = plan
        .inputs
        .iter()
        .map(|i| Source::open(&i.path))
        .collect::<Result<_>>()?;
    let d = Decisions {
        state: &state,
        score: &score,
        smoothed: None,
        origin: plan.origin(),
    };
    let w = pipeline::write_outputs(&cfg.output, &inputs, &plan.outputs, input, &d, cx)?;
    let (outputs, mut staged) = (w.outputs, w.staged);
    let mut truth = None;
    if reports(cfg, &op) {
        let whole = Whole {
            plan,
            op: &op,
            inputs: &inputs,
            state: &state,
            last,
        };
        let written = report::Written {
            outputs: &outputs,
            notes: &w.notes,
        };
        truth = whole.stage(cfg, shared, written, &mut staged, cx)?;
    }
    cx.cancel.check()?;
    pointsieve_io::staged::commit_all(staged)?;
    Ok(WriteSummary { outputs, truth })
}

/// What `write` without `--input` has for the files that cover every output.
struct Whole<'a> {
    plan: &'a ShardPlan,
    op: &'a OutputPlan,
    inputs: &'a [Source],
    state: &'a [PointState],
    last: usize,
}

impl Whole<'_> {
    /// Stages each `.vpc` over the outputs, the report, the plot and the map the run
    /// asks for; returns the truth scores (`--truth-class`).
    fn stage(
        &self,
        cfg: &Config,
        shared: &Path,
        written: report::Written,
        staged: &mut Vec<pointsieve_io::Staged>,
        cx: &RunContext,
    ) -> Result<Option<crate::report::Truth>> {
        crate::run::stage_vpcs(self.op, written.outputs, staged, cx)?;
        let truth = match cfg.truth_classes.is_empty() {
            true => None,
            false => Some(report::truth(cfg, self.inputs, self.state, self.last, cx)?),
        };
        if cfg.report.is_some() || cfg.plot.is_some() || cfg.map.is_some() {
            let ends = ends_before(shared, self.plan, self.last + 1)?;
            let mut r =
                report::run_report(cfg, self.plan, self.inputs, &ends, self.state, written)?;
            r.truth = truth.clone();
            stage_report(cfg, &r, staged, cx)?;
            if let Some(path) = &cfg.map {
                let bytes =
                    report::map_bytes(cfg, self.plan, self.inputs, self.state, &r, path, cx)?;
                staged.push(crate::run::stage_bytes(path, &bytes, &cx.temps)?);
            }
        }
        Ok(truth)
    }
}

/// True if the run writes what covers every output (a report, a plot, a map, truth
/// scores, a `.vpc` over the outputs): `write` then runs once, without `--input`.
pub(super) fn reports(cfg: &Config, op: &OutputPlan) -> bool {
    cfg.report.is_some()
        || cfg.plot.is_some()
        || cfg.map.is_some()
        || !cfg.truth_classes.is_empty()
        || op.vpcs.iter().any(|v| v.output.is_some())
}

/// The last score computed for each point, pass after pass (as the engine's score
/// array keeps it).
fn last_scores(shared: &Path, plan: &ShardPlan, last: usize) -> Result<Vec<f64>> {
    let mut s = vec![0.0f64; plan.points as usize];
    for p in 1..=last {
        for i in 0..plan.shards.len() {
            let path = pass_dir(shared, p).join(format!("shard-{i}.bin"));
            let b = read_bin(&path, plan, p, i)?
                .ok_or_else(|| Error::bad(&path, "missing shard result"))?;
            let (head, recs, _) = parse_result(&path, &b)?;
            if head.scored {
                for r in recs {
                    s[r.id as usize] = r.score;
                }
            }
        }
    }
    Ok(s)
}

/// Stages the report and the plot of a finished run, as `denoise` writes them.
fn stage_report(
    cfg: &Config,
    r: &crate::report::RunReport,
    staged: &mut Vec<pointsieve_io::Staged>,
    cx: &RunContext,
) -> Result<()> {
    if let Some(path) = &cfg.report {
        let json = serde_json::to_string_pretty(r).expect("report serialises");
        staged.push(crate::run::stage_bytes(path, json.as_bytes(), &cx.temps)?);
    }
    if let Some(path) = &cfg.plot {
        let svg = crate::report::plot_svg(path, r)?;
        staged.push(crate::run::stage_bytes(path, svg.as_bytes(), &cx.temps)?);
    }
    Ok(())
}
