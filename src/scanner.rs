//! The scanner's view in a file run: which station each point was scanned from
//! (`--scanner` for LAS/LAZ/PLY, each scan's pose for E57), and the mixed-pixel test
//! (`pointsieve_engine::beam`, `docs/method.md` §6) run before the detector's passes.
//! Without any station nothing here runs and the run's bytes are those of a run
//! without it.

use crate::config::{Config, Scanner};
use crate::pipeline::Coords;
use crate::plan::OutputPlan;
use crate::report::MixedPixels;
use pointsieve_core::beam::BeamParams;
use pointsieve_core::ids::PointState;
use pointsieve_core::params::{Method, ShiftRule};
use pointsieve_core::{Error, Result};
use pointsieve_engine::beam::{Mixed, NO_STATION, remove_mixed_pixels};
use pointsieve_engine::scratch::{Scratch, ScratchVec};
use pointsieve_io::Source;

/// The stations of a run and where each input's points find theirs.
pub(crate) struct Stations {
    /// Every station, in input order (an E57 file's scans in file order).
    pub(crate) list: Vec<[f64; 3]>,
    /// Per input: its first point id and its first station (`None`: no station).
    first: Vec<(usize, Option<u16>)>,
    /// Per input: an E57 file (its points take the station of their scan).
    e57: Vec<bool>,
}

/// Whether the mixed-pixel test joins this run's rule: always with `--scanner X,Y,Z`
/// or `poses`; by default (E57 scan poses) only under the adaptive default, so that
/// `--method sor`, `--method radius` and `--threshold paper` remain the methods they name.
pub(crate) fn wanted(cfg: &Config) -> bool {
    match cfg.scanner {
        Scanner::Off => false,
        Scanner::At(_) | Scanner::Poses => true,
        Scanner::Auto => matches!(
            &cfg.params.method,
            Method::Shift(p) if matches!(p.rule, ShiftRule::Adaptive { .. })
        ),
    }
}

/// Whether the test would run on these inputs (E57 files recognised by their first
/// bytes, as `Source::open` does); for what cannot run it (sharded runs).
pub(crate) fn applies(cfg: &Config, op: &OutputPlan) -> bool {
    let e57 = |p: &std::path::Path| {
        let mut magic = [0u8; 8];
        std::fs::File::open(p)
            .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
            .is_ok_and(|()| &magic == pointsieve_io::e57::MAGIC)
    };
    wanted(cfg)
        && (matches!(cfg.scanner, Scanner::At(_))
            || op.inputs.iter().any(|i| !i.is_stdin() && e57(&i.path)))
}

impl Stations {
    /// The stations of `inputs` under `cfg.scanner`; `None` when no point has one or
    /// the test does not join the rule ([`wanted`]).
    pub(crate) fn of(cfg: &Config, inputs: &[Source]) -> Result<Option<Stations>> {
        if !wanted(cfg) {
            return Ok(None);
        }
        let mut s = Stations {
            list: Vec::new(),
            first: Vec::with_capacity(inputs.len()),
            e57: Vec::with_capacity(inputs.len()),
        };
        let mut base = 0usize;
        let mut at_index = None;
        for inp in inputs {
            let scans = inp.scan_positions();
            let is_e57 = matches!(inp, Source::E57(_));
            let first = match (cfg.scanner, is_e57) {
                (Scanner::Off, _) => None,
                (_, true) if !scans.is_empty() => {
                    let f = s.list.len();
                    s.list.extend(scans);
                    Some(f)
                }
                (Scanner::At(p), false) => Some(*at_index.get_or_insert_with(|| {
                    s.list.push(p);
                    s.list.len() - 1
                })),
                _ => None,
            };
            if s.list.len() >= NO_STATION as usize {
                return Err(Error::Config(format!(
                    "the scanner's view takes at most {} scans",
                    NO_STATION - 1
                )));
            }
            s.first.push((base, first.map(|f| f as u16)));
            s.e57.push(is_e57);
            base += inp.count() as usize;
        }
        Ok((!s.list.is_empty()).then_some(s))
    }

    /// The station of point `id`, of scan `scan` (E57) of its input.
    #[inline]
    pub(crate) fn station(&self, id: usize, scan: Option<u16>) -> u16 {
        let j = self.first.partition_point(|f| f.0 <= id) - 1;
        match (self.first[j].1, self.e57[j]) {
            (None, _) => NO_STATION,
            (Some(f), true) => f + scan.unwrap_or(0),
            (Some(f), false) => f,
        }
    }
}

/// Runs the mixed-pixel test over the points of `station_of` (coordinates from `xyz`,
/// absolute), setting the flagged ones removed in pass 1; what it did, for the report,
/// and the flagged ids (the map draws them apart from pass 1's own).
pub(crate) fn run(
    stations: &Stations,
    station_of: &ScratchVec<u16>,
    state: &mut ScratchVec<PointState>,
    xyz: &Coords,
    inputs: &[Source],
    memory: u64,
    scratch: &Scratch,
) -> Result<(MixedPixels, Mixed)> {
    let at = absolute(xyz, inputs)?;
    let mixed = remove_mixed_pixels(
        &stations.list,
        station_of.as_slice(),
        state.as_mut_slice(),
        &*at,
        &BeamParams::default(),
        memory,
        scratch,
    )?;
    let sum = &mixed.summary;
    let report = MixedPixels {
        stations: stations.list.clone(),
        steps: sum.steps.clone(),
        judged: sum.judged,
        removed: sum.flagged,
    };
    Ok((report, mixed))
}

/// Point g's absolute coordinates, from the ingest's copy or the mapped inputs.
fn absolute<'a>(
    xyz: &'a Coords,
    inputs: &'a [Source],
) -> Result<Box<dyn Fn(usize) -> [f64; 3] + 'a>> {
    Ok(match xyz {
        Coords::Copied(c) => {
            let [x, y, z] = &**c;
            let (x, y, z) = (x.as_slice(), y.as_slice(), z.as_slice());
            Box::new(move |g| [x[g], y[g], z[g]])
        }
        Coords::Rows(r) => Box::new(move |g| r[g]),
        Coords::Mapped(_) => {
            let files = crate::pipeline::MappedFiles::of(inputs)?;
            Box::new(move |g| files.xyz(g))
        }
    })
}
