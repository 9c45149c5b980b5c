//! A randomised terrestrial-scan simulator for the mixed-pixel detector (`core::beam`):
//! a scene (a ground plane and random boxes: walls, crates, posts) ray-cast from one or
//! more stations on an azimuth × elevation grid. Each beam has a footprint: `sub` rays
//! spread over a disk of `footprint` steps; where they hit different surfaces, the
//! return is the mean of their ranges (a blend of foreground and background, as a
//! scanner's range estimate of a split beam), which is what a mixed pixel is. A beam
//! whose sub-rays mostly miss (sky) returns nothing. Range noise is Gaussian,
//! σ = `noise_abs + noise_rel · r`.
//!
//! The truth label of a return: `Mixed` when its sub-rays hit two or more surfaces and
//! its noise-free position lies more than `truth_gap` off the plane of every one of them
//! (a point really in between); `Blend` when its sub-rays hit several surfaces but it
//! lies within `truth_gap` of one of their planes (a blend of a grazing floor and a wall
//! foot lies on the floor: indistinguishable from it, and harmless; left out of the
//! scores);
//! `Surface` otherwise.
//!
//! Shared by `benches/mixed_pixels.rs` and `tests/beam_sim.rs`.

/// splitmix64: a small deterministic generator (no dependency).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03)
    }
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [a, b).
    pub fn uniform(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform(1e-12, 1.0);
        let v = self.uniform(0.0, 1.0);
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// An axis-aligned box (a wall, crate or post).
#[derive(Clone, Copy, Debug)]
pub struct Boxy {
    pub lo: [f64; 3],
    pub hi: [f64; 3],
}

/// A scene: the ground z = 0 and boxes standing on it.
pub struct Scene {
    pub boxes: Vec<Boxy>,
}

/// What a return is (see the module's doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Truth {
    Surface,
    Mixed,
    Blend,
}

/// Simulation settings.
#[derive(Clone, Copy, Debug)]
pub struct Sim {
    /// Angular step of the scan grid (radians).
    pub step: f64,
    /// Elevation range (radians).
    pub el: (f64, f64),
    /// Azimuth range (radians).
    pub az: (f64, f64),
    /// Sub-rays per beam (1: no mixed pixels at all).
    pub sub: usize,
    /// Footprint diameter in steps.
    pub footprint: f64,
    pub noise_abs: f64,
    pub noise_rel: f64,
    pub truth_gap: f64,
    /// Scanner height above the ground.
    pub height: f64,
}

impl Default for Sim {
    fn default() -> Self {
        Sim {
            step: 0.003,
            el: (-0.6, 0.45),
            az: (0.0, 2.0 * std::f64::consts::PI),
            sub: 8,
            footprint: 1.0,
            noise_abs: 0.002,
            noise_rel: 0.0001,
            truth_gap: 0.05,
            height: 1.5,
        }
    }
}

/// A random scene of `n` boxes in a 120 m square around the origin (walls: long and
/// thin; crates; posts), none closer than 2 m to the stations in `keep_clear`.
pub fn scene(rng: &mut Rng, n: usize, keep_clear: &[[f64; 3]]) -> Scene {
    let mut boxes = Vec::new();
    while boxes.len() < n {
        let (cx, cy) = (rng.uniform(-60.0, 60.0), rng.uniform(-60.0, 60.0));
        let (sx, sy, sz) = match rng.next() % 3 {
            0 if rng.next().is_multiple_of(2) => (
                rng.uniform(4.0, 20.0),
                rng.uniform(0.2, 0.5),
                rng.uniform(2.0, 6.0),
            ),
            0 => (
                rng.uniform(0.2, 0.5),
                rng.uniform(4.0, 20.0),
                rng.uniform(2.0, 6.0),
            ),
            1 => (
                rng.uniform(0.5, 3.0),
                rng.uniform(0.5, 3.0),
                rng.uniform(0.5, 2.5),
            ),
            _ => (
                rng.uniform(0.1, 0.4),
                rng.uniform(0.1, 0.4),
                rng.uniform(1.0, 5.0),
            ),
        };
        let b = Boxy {
            lo: [cx - sx / 2.0, cy - sy / 2.0, 0.0],
            hi: [cx + sx / 2.0, cy + sy / 2.0, sz],
        };
        let clear = keep_clear.iter().all(|s| {
            let dx = (s[0] - s[0].clamp(b.lo[0], b.hi[0])).abs();
            let dy = (s[1] - s[1].clamp(b.lo[1], b.hi[1])).abs();
            dx.max(dy) > 2.0
        });
        if clear {
            boxes.push(b);
        }
    }
    Scene { boxes }
}

/// The first hit of the ray o + t·d (t > 0): its range and surface id (0 the ground,
/// 1 + 6·box + face), or `None` beyond 150 m.
pub fn cast(s: &Scene, o: [f64; 3], d: [f64; 3]) -> Option<(f64, u32)> {
    let mut best = (150.0, u32::MAX);
    if d[2] < 0.0 {
        let t = -o[2] / d[2];
        if t < best.0 {
            best = (t, 0);
        }
    }
    for (bi, b) in s.boxes.iter().enumerate() {
        let (mut t0, mut t1, mut face) = (0.0f64, best.0, 0u32);
        let mut ok = true;
        for a in 0..3 {
            if d[a].abs() < 1e-15 {
                if o[a] < b.lo[a] || o[a] > b.hi[a] {
                    ok = false;
                    break;
                }
                continue;
            }
            let (mut ta, mut tb) = ((b.lo[a] - o[a]) / d[a], (b.hi[a] - o[a]) / d[a]);
            let mut f = 2 * a as u32;
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
                f += 1;
            }
            if ta > t0 {
                t0 = ta;
                face = f;
            }
            t1 = t1.min(tb);
            if t0 > t1 {
                ok = false;
                break;
            }
        }
        if ok && t0 > 0.0 && t0 < best.0 {
            best = (t0, 1 + 6 * bi as u32 + face);
        }
    }
    (best.1 != u32::MAX).then_some(best)
}

fn dir(az: f64, el: f64) -> [f64; 3] {
    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
}

/// Distance of `p` off the plane of surface `id` (as [`cast`] numbers them).
fn off_surface(s: &Scene, id: u32, p: [f64; 3]) -> f64 {
    if id == 0 {
        return p[2].abs();
    }
    let (b, f) = (&s.boxes[(id as usize - 1) / 6], (id as usize - 1) % 6);
    let a = f / 2;
    // Faces 2a and 2a+1 are the lo and hi planes as the ray met them (see `cast`).
    (p[a] - b.lo[a]).abs().min((p[a] - b.hi[a]).abs())
}

/// One station's scan: world positions, truth labels, and each return's noise-free
/// distance off the nearest surface its sub-rays hit.
pub fn scan(
    s: &Scene,
    station: [f64; 3],
    sim: &Sim,
    rng: &mut Rng,
) -> (Vec<[f64; 3]>, Vec<Truth>, Vec<f64>) {
    let (mut pts, mut truth, mut off) = (Vec::new(), Vec::new(), Vec::new());
    let cols = ((sim.az.1 - sim.az.0) / sim.step).round() as usize;
    let rows = ((sim.el.1 - sim.el.0) / sim.step).round() as usize;
    let mut hits = Vec::with_capacity(sim.sub);
    for row in 0..rows {
        let el = sim.el.0 + row as f64 * sim.step;
        for col in 0..cols {
            let az = sim.az.0 + col as f64 * sim.step;
            hits.clear();
            for k in 0..sim.sub {
                // Sub-rays on a disk of the footprint (the first is the beam's axis).
                let (da, de) = if k == 0 {
                    (0.0, 0.0)
                } else {
                    let rr = 0.5 * sim.footprint * sim.step * rng.uniform(0.0, 1.0).sqrt();
                    let th = rng.uniform(0.0, 2.0 * std::f64::consts::PI);
                    (rr * th.cos() / el.cos().max(0.1), rr * th.sin())
                };
                if let Some(h) = cast(s, station, dir(az + da, el + de)) {
                    hits.push(h);
                }
            }
            if hits.len() * 2 <= sim.sub.max(1) && !(sim.sub == 1 && hits.len() == 1) {
                continue;
            }
            let r = hits.iter().map(|h| h.0).sum::<f64>() / hits.len() as f64;
            let first = hits[0].1;
            let d = dir(az, el);
            let exact = [0, 1, 2].map(|a| station[a] + d[a] * r);
            let t = if hits.iter().all(|h| h.1 == first) {
                Truth::Surface
            } else if hits
                .iter()
                .all(|h| off_surface(s, h.1, exact) > sim.truth_gap)
            {
                Truth::Mixed
            } else {
                Truth::Blend
            };
            let rn = r + (sim.noise_abs + sim.noise_rel * r) * rng.normal();
            pts.push([0, 1, 2].map(|a| station[a] + d[a] * rn));
            truth.push(t);
            off.push(
                hits.iter()
                    .map(|h| off_surface(s, h.1, exact))
                    .fold(f64::INFINITY, f64::min),
            );
        }
    }
    (pts, truth, off)
}
