//! Radius outlier removal: points with fewer than M other points within R.

use super::{Detector, Needs, Rule};
use crate::engine::PassCx;
use pointsieve_core::Result;
use pointsieve_core::detect::radius_scores;
use pointsieve_core::neighbours::Index;
use pointsieve_core::params::RadiusParams;

/// The radius detector.
pub struct Radius {
    p: RadiusParams,
    passes: usize,
}

impl Radius {
    /// A detector with validated parameters.
    pub fn new(p: RadiusParams, passes: usize) -> Radius {
        Radius { p, passes }
    }
}

impl Detector for Radius {
    fn name(&self) -> &'static str {
        "radius"
    }

    fn max_passes(&self) -> usize {
        self.passes
    }

    fn needs(&self) -> Needs {
        Needs::Radius { r: self.p.radius }
    }

    fn pass(&mut self, cx: &mut PassCx) -> Result<Rule> {
        let r = self.p.radius;
        let halo = r * (1.0 + 1e-6) + 1e-9 * cx.fp().unit;
        cx.report.halo = halo;
        cx.sweep(
            halo,
            |c, idx| radius_scores(c, idx, r),
            |store, state, gid, pos, _| {
                let lo = pos.map(|v| v - 2.0 * r);
                let hi = pos.map(|v| v + 2.0 * r);
                let c = store.load_box(lo, hi, state, &[(gid, pos)]);
                let idx = Index::build(&c);
                let s = radius_scores(&c, &idx, r);
                let i =
                    c.id.iter()
                        .position(|&g| g == gid)
                        .expect("load_box adds its target");
                s.value[i]
            },
        )?;
        // No reduction follows the sweep: a shard certifies its owned counts here,
        // before its result is written (a no-op in a one-machine run).
        cx.certify()?;
        Ok(Rule::Below(self.p.min_neighbours as f64))
    }
}
