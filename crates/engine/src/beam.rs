//! The scanner's view in a chunked run: the mixed-pixel test of `pointsieve_core::beam`
//! (`docs/method.md` §6) over every point whose scan position (station) is known, in
//! bounded memory.
//!
//! A point's angular neighbours can lie metres apart in space (the foreground edge and
//! the background a mixed pixel hangs between), so the store's spatial chunks with a
//! small halo do not hold them; a cone from the station does. The points of each station
//! are sorted by azimuth (one scratch key of 8 bytes a point: station, azimuth bin, id)
//! and judged in azimuth sectors of at most a budgeted number of points, each loaded with
//! a halo of `rounds + 1` windows of azimuth on both sides, enough for the core's flags
//! to be those of the whole scan (a flag depends only on the points within `rounds`
//! windows of its direction). Near the zenith and the nadir a window spans more azimuth;
//! the halo is sized for the steepest judged elevation ([`MAX_ELEVATION`]), and points
//! steeper than that are not judged (kept).

use crate::scratch::{GrowVec, Scratch};
use pointsieve_core::beam::{BeamParams, angular_step, mixed_pixels};
use pointsieve_core::ids::PointState;
use pointsieve_core::{Error, Result};
use std::f64::consts::PI;

/// Points no station is known for.
pub const NO_STATION: u16 = u16::MAX;

/// Azimuth bins per turn: sectors start and end on bins, and a bin holds a few hundred
/// points of a dense scan.
const BINS: u64 = 1 << 16;

/// The steepest elevation (radians, about 80°) whose points are judged.
pub const MAX_ELEVATION: f64 = 1.396;

/// Points the angular step is estimated on (the first of each station in azimuth order):
/// a fixed count, so the estimate does not depend on the budget.
const STEP_SAMPLE: usize = 100_000;

/// Heap bytes a loaded point costs the test (its coordinates, direction, range, grid key,
/// flags and the caller's copy).
const BYTES_PER_POINT: usize = 120;

/// The mixed pixels a pass flagged: their ids, sorted, in a scratch array (charged to
/// the budget like every per-point array), and what the pass counted.
pub struct Mixed {
    /// What the pass counted.
    pub summary: BeamSummary,
    ids: GrowVec<u32>,
}

impl Mixed {
    /// The flagged point ids, ascending.
    pub fn ids(&self) -> &[u32] {
        self.ids.as_slice()
    }

    /// Whether point g was flagged.
    pub fn contains(&self, g: usize) -> bool {
        u32::try_from(g).is_ok_and(|g| self.ids().binary_search(&g).is_ok())
    }
}

/// What the pass found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BeamSummary {
    /// Points judged (alive, with a station, not steeper than [`MAX_ELEVATION`]).
    pub judged: u64,
    /// Mixed pixels flagged (their state set removed in pass 1).
    pub flagged: u64,
    /// Each station's estimated angular step (radians), `None` with too few points.
    pub steps: Vec<Option<f64>>,
    /// Sectors loaded.
    pub sectors: u64,
}

fn azimuth_bin(v: [f64; 3]) -> u64 {
    let a = v[1].atan2(v[0]).rem_euclid(2.0 * PI);
    ((a / (2.0 * PI) * BINS as f64) as u64).min(BINS - 1)
}

fn sub(p: [f64; 3], s: [f64; 3]) -> [f64; 3] {
    [p[0] - s[0], p[1] - s[1], p[2] - s[2]]
}

/// Flags the mixed pixels among the alive points that have a station, setting their
/// state to removed in pass 1 (before any detector's pass: they are no one's neighbour).
/// `station_of[g]` is point g's index in `stations` or [`NO_STATION`]; `xyz(g)` its
/// coordinates in the frame of `stations`. Heap within a fifth of `memory`.
pub fn remove_mixed_pixels(
    stations: &[[f64; 3]],
    station_of: &[u16],
    state: &mut [PointState],
    xyz: &dyn Fn(usize) -> [f64; 3],
    params: &BeamParams,
    memory: u64,
    scratch: &Scratch,
) -> Result<Mixed> {
    params.validate().map_err(Error::Config)?;
    let n = station_of.len();
    if n > u32::MAX as usize {
        return Err(Error::Config(
            "the scanner's view takes at most 2^32 points".into(),
        ));
    }
    let judged = |g: usize| {
        let s = station_of[g];
        s != NO_STATION && state[g].is_alive()
    };
    let m = (0..n).filter(|&g| judged(g)).count();
    let mut keys = scratch.alloc::<u64>(m, "beam-keys.bin")?;
    let ks = keys.as_mut_slice();
    for (at, g) in (0..n).filter(|&g| judged(g)).enumerate() {
        let s = station_of[g];
        let bin = azimuth_bin(sub(xyz(g), stations[s as usize]));
        ks[at] = ((s as u64) << 48) | (bin << 32) | g as u64;
    }
    ks.sort_unstable();
    let limit = ((memory as usize / 5) / BYTES_PER_POINT).max(20_000);
    let mut sum = BeamSummary {
        steps: vec![None; stations.len()],
        ..BeamSummary::default()
    };
    let mut flagged = GrowVec::new("beam-flagged");
    let mut start = 0;
    while start < ks.len() {
        let s = (ks[start] >> 48) as usize;
        let end = start + ks[start..].partition_point(|&k| (k >> 48) as usize == s);
        let one = Station {
            at: stations[s],
            keys: &ks[start..end],
            xyz,
            params,
        };
        sum.steps[s] = one.run(limit, &mut flagged, &mut sum, scratch)?;
        start = end;
    }
    drop(keys);
    flagged.as_mut_slice().sort_unstable();
    for &g in flagged.as_slice() {
        state[g as usize] = PointState::removed_in(1);
    }
    sum.flagged = flagged.len() as u64;
    Ok(Mixed {
        summary: sum,
        ids: flagged,
    })
}

/// One station's points, sorted by azimuth bin.
struct Station<'a> {
    at: [f64; 3],
    keys: &'a [u64],
    xyz: &'a dyn Fn(usize) -> [f64; 3],
    params: &'a BeamParams,
}

fn id_of(k: u64) -> usize {
    (k & 0xFFFF_FFFF) as usize
}

fn bin_of(k: u64) -> u64 {
    (k >> 32) & 0xFFFF
}

impl Station<'_> {
    /// Judges the station sector by sector, appending the flagged ids; returns its step.
    fn run(
        &self,
        limit: usize,
        flagged: &mut GrowVec<u32>,
        sum: &mut BeamSummary,
        scratch: &Scratch,
    ) -> Result<Option<f64>> {
        let sample: Vec<[f64; 3]> = self.keys[..self.keys.len().min(STEP_SAMPLE)]
            .iter()
            .map(|&k| (self.xyz)(id_of(k)))
            .collect();
        let Some(step) = angular_step(self.at, &sample, 0.05) else {
            return Ok(None);
        };
        drop(sample);
        // A window of chord w spans w / cos(el) of azimuth at elevation el.
        let w = step * self.params.window_steps;
        let halo_angle = (self.params.rounds + 1) as f64 * w / MAX_ELEVATION.cos();
        let halo = ((halo_angle / (2.0 * PI) * BINS as f64).ceil() as u64).min(BINS / 2);
        let (mut pts, mut loaded) = (Vec::new(), Vec::new());
        let mut a = 0;
        while a < self.keys.len() {
            // The sector: whole bins, up to `limit` points (at least one bin).
            let mut b = (a + limit).min(self.keys.len());
            if b < self.keys.len() {
                let last = bin_of(self.keys[b]);
                let cut = self.keys[a..b].partition_point(|&k| bin_of(k) < last);
                b = if cut > 0 {
                    a + cut
                } else {
                    a + self.keys[a..].partition_point(|&k| bin_of(k) <= last)
                };
            }
            let (lo, hi) = (bin_of(self.keys[a]), bin_of(self.keys[b - 1]));
            pts.clear();
            loaded.clear();
            self.load(lo, hi, halo, &mut pts, &mut loaded);
            let f = mixed_pixels(self.at, &pts, step, self.params);
            // The sector is whole bins, so its own points are those of bins lo..=hi.
            for (i, &k) in loaded.iter().enumerate() {
                let core = (lo..=hi).contains(&bin_of(k));
                if f[i] && core && self.steep_enough(pts[i]) {
                    flagged.push(id_of(k) as u32, scratch)?;
                }
            }
            sum.judged += self.keys[a..b]
                .iter()
                .filter(|&&k| self.steep_enough((self.xyz)(id_of(k))))
                .count() as u64;
            sum.sectors += 1;
            a = b;
        }
        Ok(Some(step))
    }

    /// Not steeper than [`MAX_ELEVATION`] from the station.
    fn steep_enough(&self, p: [f64; 3]) -> bool {
        let v = sub(p, self.at);
        let h = (v[0] * v[0] + v[1] * v[1]).sqrt();
        v[2].atan2(h).abs() <= MAX_ELEVATION
    }

    /// Loads the points (and their keys) of bins `lo - halo ..= hi + halo` (around the
    /// turn).
    fn load(&self, lo: u64, hi: u64, halo: u64, pts: &mut Vec<[f64; 3]>, keys: &mut Vec<u64>) {
        let span = hi - lo + 1 + 2 * halo;
        let mut take = |from: u64, to: u64| {
            // Bins from..to (exclusive), within one turn.
            let i = self.keys.partition_point(|&k| bin_of(k) < from);
            let j = self.keys.partition_point(|&k| bin_of(k) < to);
            for &k in &self.keys[i..j] {
                keys.push(k);
                pts.push((self.xyz)(id_of(k)));
            }
        };
        if span >= BINS {
            take(0, BINS);
            return;
        }
        let from = (lo + BINS - halo) % BINS;
        let to = (hi + halo + 1) % BINS;
        if from < to {
            take(from, to);
        } else {
            take(from, BINS);
            take(0, to);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ring of walls around a station at the origin: walls at range 5 over some
    /// azimuth spans, 10 behind elsewhere, one beam at each edge of a span returning a
    /// blend between 6 and 9 (mixed, a different one on each row); and the ids of those
    /// mixed beams.
    fn ring() -> (Vec<[f64; 3]>, Vec<usize>) {
        let step = 0.003;
        let cols = (2.0 * PI / step) as usize;
        let (mut pts, mut mixed) = (Vec::new(), Vec::new());
        for row in 0..24 {
            let e = (row as f64 - 12.0) * step;
            for col in 0..cols {
                let a = col as f64 * step;
                let span = (col / 150) % 2 == 0;
                let edge = col % 150 == 0 && col > 0;
                let r = if edge {
                    mixed.push(pts.len());
                    6.0 + 3.0 * ((row * 3) % 8) as f64 / 8.0
                } else if span {
                    5.0
                } else {
                    10.0
                };
                pts.push([r * e.cos() * a.cos(), r * e.cos() * a.sin(), r * e.sin()]);
            }
        }
        (pts, mixed)
    }

    fn flags(pts: &[[f64; 3]], memory: u64) -> (Vec<bool>, BeamSummary) {
        let mut state = vec![PointState::ALIVE; pts.len()];
        let of = vec![0u16; pts.len()];
        let sum = remove_mixed_pixels(
            &[[0.0; 3]],
            &of,
            &mut state,
            &|g| pts[g],
            &BeamParams::default(),
            memory,
            &Scratch::heap(),
        )
        .unwrap();
        let flags: Vec<bool> = state.iter().map(|s| !s.is_alive()).collect();
        // The ids the pass returns are the points it removed.
        assert!((0..pts.len()).all(|g| sum.contains(g) == flags[g]));
        assert_eq!(sum.ids().len(), flags.iter().filter(|&&f| f).count());
        (flags, sum.summary)
    }

    #[test]
    fn sectors_give_the_flags_of_the_whole_scan() {
        let (pts, mixed) = ring();
        let (whole, one) = flags(&pts, 1 << 30);
        assert_eq!(one.sectors, 1);
        // 20 000 points a sector: the ring's 50 000 in three, around the turn.
        let (parts, many) = flags(&pts, 1);
        assert!(many.sectors >= 3, "{many:?}");
        assert_eq!(whole, parts);
        let found = mixed.iter().filter(|&&i| whole[i]).count();
        // Measured 202 of 312 (the test misses some on the ring's top and bottom rows,
        // whose groups are a row short): a floor against regressions.
        assert!(found * 10 >= mixed.len() * 6, "{found} of {}", mixed.len());
        let wrong = whole.iter().filter(|&&f| f).count() - found;
        assert!(wrong * 100 <= pts.len(), "{wrong} surface points flagged");
    }

    #[test]
    fn points_without_a_station_are_not_judged() {
        let (pts, _) = ring();
        let mut state = vec![PointState::ALIVE; pts.len()];
        let sum = remove_mixed_pixels(
            &[[0.0; 3]],
            &vec![NO_STATION; pts.len()],
            &mut state,
            &|g| pts[g],
            &BeamParams::default(),
            1 << 30,
            &Scratch::heap(),
        )
        .unwrap()
        .summary;
        assert_eq!(sum.judged, 0);
        assert!(state.iter().all(|s| s.is_alive()));
    }
}
