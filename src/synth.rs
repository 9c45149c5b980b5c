//! Synthetic lidar-like point clouds with per-point ground truth.
//!
//! Used to test and benchmark the denoiser: every generated point carries a
//! [`Truth`] label saying whether it lies on a real surface or is noise, and of
//! which kind. All coordinates are in metres.
//!
//! * [`generate`] returns a [`SynthCloud`] (arrays per axis) whose records are
//!   shuffled with a deterministic Fisher–Yates shuffle.
//! * [`generate_ordered`] returns the same points in generation order.
//! * [`generate_into`] streams the points of [`generate_ordered`] one by one
//!   to a callback without storing them, for very large files.
//! * [`truth_counts`] gives the exact number of points of each [`Truth`] that
//!   the functions above produce.
//!
//! `n` is always the total number of points including noise; exactly `n`
//! points are produced. The count of every noise type is a fixed fraction of
//! `n` (rounded to the nearest integer), so the noise mix is the same from
//! 10 thousand to hundreds of millions of points. Generation is O(n) and
//! single-threaded.
//!
//! # Kinds
//!
//! * **`plane`** ([`SynthKind::Plane`]): a 100 m × 100 m slightly tilted plane,
//!   `z = 20 + 0.05 x + 0.02 y` for `x, y` in `[0, 100]` (so `z` in
//!   `[20, 27]`). Surface points are uniform over the square, displaced along
//!   the normal by Gaussian noise with sd 0.01 m.
//! * **`cylinder`** ([`SynthKind::Cylinder`]): the lateral surface of a
//!   cylinder of radius 1 m and height 4 m, axis along `z`, centre
//!   `(0, 0, 2)` (so `z` in `[0, 4]`; no caps). Surface points are uniform on
//!   the surface with Gaussian radial noise of sd 0.01 m. The true geometry is
//!   returned in [`SynthCloud::cylinder`]. With `n = 10_000` this is the
//!   Table 1 test object.
//! * **`sphere`** ([`SynthKind::Sphere`]): a sphere of radius 5 m centred at
//!   `(0, 0, 5)`, uniform surface points with Gaussian radial noise of sd
//!   0.01 m.
//! * **`scene`** ([`SynthKind::Scene`]): a 200 m × 200 m airborne-lidar-like
//!   scene offset by [`SCENE_OFFSET`] (x + 500 000, y + 5 000 000, z + 100),
//!   so that UTM-like magnitudes are exercised and every coordinate is
//!   positive. It contains:
//!   - terrain: a smooth height field (a sum of four sines) with heights in
//!     `[0, 10]` m above the offset;
//!   - 8 box buildings (rotated rectangles, 10–30 m sides) with flat roofs
//!     5–20 m above the highest terrain under them; roofs and walls are
//!     sampled, with about 5 % of the surface points on walls;
//!   - about 60 trees: points scattered through ellipsoidal crowns (radius
//!     2–5 m) roughly 3.5–9.5 m above the terrain, with 30 % of the returns
//!     under a crown reaching the ground. Tree points look noisy but are
//!     real objects and are labelled [`Truth::Surface`].
//!
//!   Surface points have Gaussian noise of sd 0.02 m (vertical on terrain and
//!   roofs, horizontal on walls; tree crown points are already volumetric).
//!   The extent is fixed whatever `n` is: the point density is uniform over
//!   the ground area and equals `n / 40 000` points per m². The layout
//!   (buildings, trees) depends only on the seed, not on `n`.
//!
//! Surface Gaussian noise is truncated at 4 sd (0.04 m for plane, cylinder
//! and sphere, 0.08 m for the scene), so it never overlaps the
//! surface-attached noise below.
//!
//! # Noise types
//!
//! * [`Truth::UniformOutlier`]: isolated points uniform in a box around the
//!   object. Plane: the bounding box of the surface extended 20 m up and down
//!   (`[0, 100]² × [0, 47]`). Cylinder: `[-2, 2]² × [-1, 5]`. Sphere:
//!   `[-7, 7]² × [-2, 12]`. Scene: uniform over the ground area and uniform in
//!   height from 1 m to 100 m above the terrain ("in the air").
//! * [`Truth::Cluster`]: small dense clusters (birds, dust): 5–20 points
//!   uniform in a ball of radius 0.15 m (every pair within 0.3 m). Plane:
//!   5–30 m above the plane. Sphere: anywhere in the outlier box at least
//!   0.5 m outside the sphere. Scene: 5–30 m above the top surface (terrain,
//!   roof or tree crown). Cluster sizes are drawn uniformly in 5..=20 (only
//!   when fewer than 5 cluster points exist in total is a cluster smaller).
//! * [`Truth::Ghost`] (scene only): a sparse multipath layer 1–5 m below the
//!   terrain surface, uniform over the ground area.
//! * [`Truth::SurfaceNoise`]: points attached to the surface but displaced
//!   off it. Plane: 0.3–1.0 m along the normal, either side. Cylinder and
//!   sphere: radial offset of 0.05–0.3 m, inwards or outwards. Scene:
//!   0.3–1.0 m along the terrain normal or vertically off a roof, either
//!   side.
//!
//! # Noise mix
//!
//! Fractions of `n` (exact counts: [`truth_counts`]):
//!
//! | kind     | surface noise | uniform outliers | clusters | ghost | total noise |
//! |----------|---------------|------------------|----------|-------|-------------|
//! | plane    | 1.0 %         | 1.0 %            | 0.5 %    | –     | 2.5 %       |
//! | cylinder | 3.0 %         | 2.0 %            | –        | –     | 5.0 %       |
//! | sphere   | 2.5 %         | 2.0 %            | 0.5 %    | –     | 5.0 %       |
//! | scene    | 1.0 %         | 0.8 %            | 0.4 %    | 0.8 % | 3.0 %       |
//!
//! # Order and determinism
//!
//! The output is bit-identical for the same `(kind, n, seed)` on every
//! machine: the generator uses its own xoshiro256** PRNG (seeded by
//! SplitMix64), and its own `sin`, `cos` and `ln` built only from IEEE-754
//! basic operations (`+ - * /`, `sqrt`), which are correctly rounded
//! everywhere, instead of the platform's math library. Nothing depends on
//! hashing or threads.
//!
//! Each truth class draws from its own random stream, and [`generate_into`]
//! interleaves the classes evenly (a deterministic largest-deficit schedule),
//! so even the unshuffled order spreads the noise through the whole file. As a
//! consequence the surface points for a smaller `n` are a prefix of the
//! surface points for a larger `n` with the same seed.

use pointsieve_core::Result;
use pointsieve_io::las;
use std::f64::consts::{FRAC_PI_2, TAU};
use std::path::Path;

mod rng;
use rng::{Rng, sin_cos};

// ===========================================================================
// Public API
// ===========================================================================

/// Which generated cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthKind {
    /// A 100 m × 100 m slightly tilted plane.
    Plane,
    /// The lateral surface of a cylinder, radius 1 m, height 4 m.
    Cylinder,
    /// A sphere of radius 5 m.
    Sphere,
    /// A 200 m × 200 m scene: terrain, buildings, trees, at UTM-like offsets.
    Scene,
}

impl SynthKind {
    /// Every kind, in declaration order.
    pub const ALL: [SynthKind; 4] = [
        SynthKind::Plane,
        SynthKind::Cylinder,
        SynthKind::Sphere,
        SynthKind::Scene,
    ];

    /// Parses a kind from its [`name`](SynthKind::name) (case-insensitive,
    /// surrounding whitespace ignored).
    pub fn parse(s: &str) -> Option<SynthKind> {
        let s = s.trim();
        Self::ALL
            .into_iter()
            .find(|k| k.name().eq_ignore_ascii_case(s))
    }

    /// The lower-case name: `plane`, `cylinder`, `sphere` or `scene`.
    pub fn name(self) -> &'static str {
        match self {
            SynthKind::Plane => "plane",
            SynthKind::Cylinder => "cylinder",
            SynthKind::Sphere => "sphere",
            SynthKind::Scene => "scene",
        }
    }
}

/// What a generated point is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Truth {
    /// A point on a real surface (including tree crowns in the scene).
    Surface = 0,
    /// An isolated outlier uniform in a box or in the air.
    UniformOutlier = 1,
    /// A point of a small dense floating cluster (bird, dust).
    Cluster = 2,
    /// A multipath ghost point below the ground (scene only).
    Ghost = 3,
    /// A point attached to a surface but displaced off it.
    SurfaceNoise = 4,
}

impl Truth {
    /// Every truth class, indexed by its `u8` value.
    pub const ALL: [Truth; 5] = [
        Truth::Surface,
        Truth::UniformOutlier,
        Truth::Cluster,
        Truth::Ghost,
        Truth::SurfaceNoise,
    ];

    /// True for every class but [`Truth::Surface`].
    pub fn is_noise(self) -> bool {
        self != Truth::Surface
    }

    #[cfg(test)]
    /// The class with the given `u8` value, if any.
    pub fn from_u8(v: u8) -> Option<Truth> {
        Self::ALL.get(usize::from(v)).copied()
    }
}

/// A generated cloud in metres, arrays per axis.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthCloud {
    /// X coordinates.
    pub x: Vec<f64>,
    /// Y coordinates.
    pub y: Vec<f64>,
    /// Z coordinates.
    pub z: Vec<f64>,
    /// Ground-truth class of each point.
    pub truth: Vec<Truth>,
    /// The kind that was generated.
    pub kind: SynthKind,
    /// For the cylinder: axis and radius of the true surface, for error measures.
    pub cylinder: Option<CylinderTruth>,
}

impl SynthCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    #[cfg(test)]
    /// Number of points of each class, indexed by `Truth as usize`.
    pub fn count_by_truth(&self) -> [usize; 5] {
        let mut c = [0usize; 5];
        for &t in &self.truth {
            c[t as usize] += 1;
        }
        c
    }
}

/// The true surface of the generated cylinder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CylinderTruth {
    /// Centre of the cylinder (midpoint of the axis segment).
    pub centre: [f64; 3],
    /// Unit axis direction.
    pub axis: [f64; 3],
    /// Radius of the lateral surface.
    pub radius: f64,
    /// Length of the cylinder along its axis.
    pub height: f64,
}

/// Offset added to every scene coordinate (x, y, z), in metres.
pub const SCENE_OFFSET: [f64; 3] = [500_000.0, 5_000_000.0, 100.0];

/// Exact number of points of each class that [`generate`] produces for
/// `(kind, n)`, indexed by `Truth as usize`. The entries sum to `n`.
pub fn truth_counts(kind: SynthKind, n: usize) -> [usize; 5] {
    let bp = mix_basis_points(kind);
    let mut c = [0usize; 5];
    let mut noise = 0usize;
    for (ci, &b) in c.iter_mut().zip(bp.iter()).skip(1) {
        *ci = ((n as u128 * u128::from(b) + 5_000) / 10_000) as usize;
        noise += *ci;
    }
    // Fractions total at most 5 %, so rounding never exceeds n.
    c[0] = n - noise;
    c
}

/// Generates `n` points (noise included) of the given kind, shuffled.
///
/// Equal to [`generate_ordered`] followed by a deterministic Fisher–Yates
/// shuffle of the records.
pub fn generate(kind: SynthKind, n: usize, seed: u64) -> SynthCloud {
    let mut cloud = generate_ordered(kind, n, seed);
    let mut rng = Rng::new(seed, STREAM_SHUFFLE);
    for i in (1..cloud.x.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        cloud.x.swap(i, j);
        cloud.y.swap(i, j);
        cloud.z.swap(i, j);
        cloud.truth.swap(i, j);
    }
    cloud
}

/// Generates `n` points (noise included) of the given kind in generation
/// order (the order of [`generate_into`]), without shuffling.
pub fn generate_ordered(kind: SynthKind, n: usize, seed: u64) -> SynthCloud {
    let mut cloud = SynthCloud {
        x: Vec::with_capacity(n),
        y: Vec::with_capacity(n),
        z: Vec::with_capacity(n),
        truth: Vec::with_capacity(n),
        kind,
        cylinder: match kind {
            SynthKind::Cylinder => Some(CylinderTruth {
                centre: [0.0, 0.0, CYL_HEIGHT / 2.0],
                axis: [0.0, 0.0, 1.0],
                radius: CYL_RADIUS,
                height: CYL_HEIGHT,
            }),
            _ => None,
        },
    };
    generate_into(kind, n, seed, |x, y, z, t| {
        cloud.x.push(x);
        cloud.y.push(y);
        cloud.z.push(z);
        cloud.truth.push(t);
    });
    cloud
}

/// Streams the `n` points of [`generate_ordered`] to `f(x, y, z, truth)` in
/// a deterministic order, without holding them in memory.
pub fn generate_into<F: FnMut(f64, f64, f64, Truth)>(kind: SynthKind, n: usize, seed: u64, f: F) {
    let counts = truth_counts(kind, n);
    match kind {
        SynthKind::Plane => run(&Plane::build(), counts, seed, f),
        SynthKind::Cylinder => run(&Cylinder, counts, seed, f),
        SynthKind::Sphere => run(&Sphere, counts, seed, f),
        SynthKind::Scene => run(&Scene::build(seed), counts, seed, f),
    }
}

// ===========================================================================
// Noise mix and the interleaving driver
// ===========================================================================

/// Fraction of each class in basis points (1/10 000), indexed by
/// `Truth as usize`; index 0 (surface) is the remainder and ignored.
fn mix_basis_points(kind: SynthKind) -> [u32; 5] {
    match kind {
        SynthKind::Plane => [0, 100, 50, 0, 100],
        SynthKind::Cylinder => [0, 200, 0, 0, 300],
        SynthKind::Sphere => [0, 200, 50, 0, 250],
        SynthKind::Scene => [0, 80, 40, 80, 100],
    }
}

const STREAM_CLASS_BASE: u64 = 0x100;
const STREAM_SHUFFLE: u64 = 0x200;
const STREAM_LAYOUT: u64 = 0x300;

const CLUSTER_MIN: usize = 5;
const CLUSTER_MAX: usize = 20;
const CLUSTER_RADIUS: f64 = 0.15;

/// One generated object: how to sample each class of point.
trait Model {
    fn surface(&self, rng: &mut Rng) -> [f64; 3];
    fn outlier(&self, rng: &mut Rng) -> [f64; 3];
    fn surface_noise(&self, rng: &mut Rng) -> [f64; 3];
    fn cluster_centre(&self, _rng: &mut Rng) -> [f64; 3] {
        unreachable!("this kind has no clusters")
    }
    fn ghost(&self, _rng: &mut Rng) -> [f64; 3] {
        unreachable!("this kind has no ghost points")
    }
}

/// State of the cluster class: the current cluster and what is left.
struct Clusters {
    remaining: usize,
    left_in_cluster: usize,
    centre: [f64; 3],
}

impl Clusters {
    fn next<M: Model>(&mut self, m: &M, rng: &mut Rng) -> [f64; 3] {
        if self.left_in_cluster == 0 {
            let r = self.remaining;
            self.left_in_cluster = if r <= CLUSTER_MAX {
                r
            } else {
                // Leave at least CLUSTER_MIN points for the next cluster.
                let hi = CLUSTER_MAX.min(r - CLUSTER_MIN);
                CLUSTER_MIN + rng.below((hi - CLUSTER_MIN + 1) as u64) as usize
            };
            self.centre = m.cluster_centre(rng);
        }
        self.left_in_cluster -= 1;
        self.remaining -= 1;
        let o = rng.in_ball(CLUSTER_RADIUS);
        [
            self.centre[0] + o[0],
            self.centre[1] + o[1],
            self.centre[2] + o[2],
        ]
    }
}

/// Emits exactly `counts[c]` points of each class, interleaved evenly: at
/// each step the class whose emitted count lags its ideal share the most is
/// chosen (ties go to the lower class index). Deficits stay above `-n`, and
/// at the end they are multiples of `n` summing to zero, so all are zero:
/// the counts are exact.
fn run<M: Model, F: FnMut(f64, f64, f64, Truth)>(m: &M, counts: [usize; 5], seed: u64, mut f: F) {
    let n: usize = counts.iter().sum();
    let nn = n as i64;
    let k = counts.map(|c| c as i64);
    let mut rngs: [Rng; 5] = std::array::from_fn(|i| Rng::new(seed, STREAM_CLASS_BASE + i as u64));
    let mut clusters = Clusters {
        remaining: counts[Truth::Cluster as usize],
        left_in_cluster: 0,
        centre: [0.0; 3],
    };
    let mut deficit = [0i64; 5];
    for _ in 0..n {
        let mut best = 0usize;
        let mut best_d = i64::MIN;
        for (c, (d, &kc)) in deficit.iter_mut().zip(k.iter()).enumerate() {
            *d += kc;
            if *d > best_d {
                best_d = *d;
                best = c;
            }
        }
        deficit[best] -= nn;
        let rng = &mut rngs[best];
        let truth = Truth::ALL[best];
        let p = match truth {
            Truth::Surface => m.surface(rng),
            Truth::UniformOutlier => m.outlier(rng),
            Truth::Cluster => clusters.next(m, rng),
            Truth::Ghost => m.ghost(rng),
            Truth::SurfaceNoise => m.surface_noise(rng),
        };
        f(p[0], p[1], p[2], truth);
    }
}

// ===========================================================================
// Plane
// ===========================================================================

const PLANE_EXTENT: f64 = 100.0;
const PLANE_Z0: f64 = 20.0;
const PLANE_AX: f64 = 0.05;
const PLANE_AY: f64 = 0.02;
const PLANE_SD: f64 = 0.01;

struct Plane {
    normal: [f64; 3],
}

impl Plane {
    fn build() -> Plane {
        let len = (PLANE_AX * PLANE_AX + PLANE_AY * PLANE_AY + 1.0).sqrt();
        Plane {
            normal: [-PLANE_AX / len, -PLANE_AY / len, 1.0 / len],
        }
    }

    fn height(x: f64, y: f64) -> f64 {
        PLANE_Z0 + PLANE_AX * x + PLANE_AY * y
    }

    fn offset_point(&self, rng: &mut Rng, d: impl FnOnce(&mut Rng) -> f64) -> [f64; 3] {
        let x = rng.range(0.0, PLANE_EXTENT);
        let y = rng.range(0.0, PLANE_EXTENT);
        let z = Plane::height(x, y);
        let d = d(rng);
        [
            x + d * self.normal[0],
            y + d * self.normal[1],
            z + d * self.normal[2],
        ]
    }
}

impl Model for Plane {
    fn surface(&self, rng: &mut Rng) -> [f64; 3] {
        self.offset_point(rng, |r| r.normal_trunc(PLANE_SD))
    }

    fn outlier(&self, rng: &mut Rng) -> [f64; 3] {
        let zmax = Plane::height(PLANE_EXTENT, PLANE_EXTENT);
        [
            rng.range(0.0, PLANE_EXTENT),
            rng.range(0.0, PLANE_EXTENT),
            rng.range(PLANE_Z0 - 20.0, zmax + 20.0),
        ]
    }

    fn surface_noise(&self, rng: &mut Rng) -> [f64; 3] {
        self.offset_point(rng, |r| r.sign() * r.range(0.3, 1.0))
    }

    fn cluster_centre(&self, rng: &mut Rng) -> [f64; 3] {
        let x = rng.range(0.0, PLANE_EXTENT);
        let y = rng.range(0.0, PLANE_EXTENT);
        [x, y, Plane::height(x, y) + rng.range(5.0, 30.0)]
    }
}

// ===========================================================================
// Cylinder
// ===========================================================================

const CYL_RADIUS: f64 = 1.0;
const CYL_HEIGHT: f64 = 4.0;
const CYL_SD: f64 = 0.01;

struct Cylinder;

impl Cylinder {
    fn at_radius(rng: &mut Rng, r: impl FnOnce(&mut Rng) -> f64) -> [f64; 3] {
        let (s, c) = sin_cos(TAU * rng.uniform());
        let z = rng.range(0.0, CYL_HEIGHT);
        let r = r(rng);
        [r * c, r * s, z]
    }
}

impl Model for Cylinder {
    fn surface(&self, rng: &mut Rng) -> [f64; 3] {
        Cylinder::at_radius(rng, |r| CYL_RADIUS + r.normal_trunc(CYL_SD))
    }

    fn outlier(&self, rng: &mut Rng) -> [f64; 3] {
        [
            rng.range(-2.0, 2.0),
            rng.range(-2.0, 2.0),
            rng.range(-1.0, 5.0),
        ]
    }

    fn surface_noise(&self, rng: &mut Rng) -> [f64; 3] {
        Cylinder::at_radius(rng, |r| CYL_RADIUS + r.sign() * r.range(0.05, 0.3))
    }
}

// ===========================================================================
// Sphere
// ===========================================================================

const SPH_RADIUS: f64 = 5.0;
const SPH_CENTRE: [f64; 3] = [0.0, 0.0, 5.0];
const SPH_SD: f64 = 0.01;

struct Sphere;

impl Sphere {
    fn at_radius(rng: &mut Rng, r: impl FnOnce(&mut Rng) -> f64) -> [f64; 3] {
        let d = rng.unit_vector();
        let r = r(rng);
        [
            SPH_CENTRE[0] + r * d[0],
            SPH_CENTRE[1] + r * d[1],
            SPH_CENTRE[2] + r * d[2],
        ]
    }

    fn in_box(rng: &mut Rng) -> [f64; 3] {
        [
            rng.range(-7.0, 7.0),
            rng.range(-7.0, 7.0),
            rng.range(-2.0, 12.0),
        ]
    }
}

impl Model for Sphere {
    fn surface(&self, rng: &mut Rng) -> [f64; 3] {
        Sphere::at_radius(rng, |r| SPH_RADIUS + r.normal_trunc(SPH_SD))
    }

    fn outlier(&self, rng: &mut Rng) -> [f64; 3] {
        Sphere::in_box(rng)
    }

    fn surface_noise(&self, rng: &mut Rng) -> [f64; 3] {
        Sphere::at_radius(rng, |r| SPH_RADIUS + r.sign() * r.range(0.05, 0.3))
    }

    fn cluster_centre(&self, rng: &mut Rng) -> [f64; 3] {
        let min_r = SPH_RADIUS + 0.5;
        loop {
            let p = Sphere::in_box(rng);
            let d = [
                p[0] - SPH_CENTRE[0],
                p[1] - SPH_CENTRE[1],
                p[2] - SPH_CENTRE[2],
            ];
            if d[0] * d[0] + d[1] * d[1] + d[2] * d[2] >= min_r * min_r {
                return p;
            }
        }
    }
}

// ===========================================================================
// Scene
// ===========================================================================

const SCENE_EXTENT: f64 = 200.0;
const SCENE_SD: f64 = 0.02;
const SCENE_BUILDINGS: usize = 8;
const SCENE_TREES: usize = 60;
/// Fraction of surface points sampled on building walls.
const SCENE_WALL_FRACTION: f64 = 0.05;
/// Probability that a return inside a crown footprint hits the crown.
const SCENE_CROWN_HIT: f64 = 0.7;
const GRID_CELL: f64 = 10.0;
const GRID_N: usize = 20;

/// Terrain: amplitude (sums to 5), wave vector (x, y), phase.
const TERRAIN_WAVES: [(f64, f64, f64, f64); 4] = [
    (2.5, TAU / 260.0, 0.0, 0.3),
    (1.5, 0.0, TAU / 190.0, 1.1),
    (0.7, TAU / 110.0, TAU / 110.0, 2.0),
    (0.3, TAU / 47.0, -TAU / 47.0, 0.5),
];

/// Terrain height in `[0, 10]` at local coordinates.
fn terrain(x: f64, y: f64) -> f64 {
    let mut h = 5.0;
    for &(a, kx, ky, ph) in &TERRAIN_WAVES {
        h += a * sin_cos(kx * x + ky * y + ph).0;
    }
    h
}

/// Terrain height and gradient `(h, dh/dx, dh/dy)`.
fn terrain_grad(x: f64, y: f64) -> (f64, f64, f64) {
    let (mut h, mut gx, mut gy) = (5.0, 0.0, 0.0);
    for &(a, kx, ky, ph) in &TERRAIN_WAVES {
        let (s, c) = sin_cos(kx * x + ky * y + ph);
        h += a * s;
        gx += a * kx * c;
        gy += a * ky * c;
    }
    (h, gx, gy)
}

fn scene_out(x: f64, y: f64, z: f64) -> [f64; 3] {
    [
        x + SCENE_OFFSET[0],
        y + SCENE_OFFSET[1],
        z + SCENE_OFFSET[2],
    ]
}

/// A rotated rectangular box building with a flat roof.
struct Building {
    cx: f64,
    cy: f64,
    cos: f64,
    sin: f64,
    hx: f64,
    hy: f64,
    /// Bounding-circle radius.
    bound: f64,
    /// Roof height (local z).
    roof: f64,
}

impl Building {
    fn contains(&self, x: f64, y: f64) -> bool {
        let (dx, dy) = (x - self.cx, y - self.cy);
        let u = dx * self.cos + dy * self.sin;
        let v = -dx * self.sin + dy * self.cos;
        u.abs() <= self.hx && v.abs() <= self.hy
    }

    fn corner(&self, u: f64, v: f64) -> (f64, f64) {
        (
            self.cx + u * self.cos - v * self.sin,
            self.cy + u * self.sin + v * self.cos,
        )
    }
}

/// A tree crown: an ellipsoid with a horizontal circular section.
struct Tree {
    cx: f64,
    cy: f64,
    r: f64,
    /// Crown centre height (local z).
    zc: f64,
    /// Vertical semi-axis.
    az: f64,
}

impl Tree {
    /// Squared normalised horizontal distance from the crown axis.
    fn rho2(&self, x: f64, y: f64) -> f64 {
        let (dx, dy) = (x - self.cx, y - self.cy);
        (dx * dx + dy * dy) / (self.r * self.r)
    }
}

/// One wall: a vertical rectangle above a building edge.
struct Wall {
    x0: f64,
    y0: f64,
    dx: f64,
    dy: f64,
    /// Outward unit normal.
    nx: f64,
    ny: f64,
    roof: f64,
}

/// Uniform grid over the scene listing objects whose bounding circle
/// touches each cell.
struct Grid {
    start: Vec<u32>,
    items: Vec<u32>,
}

fn grid_cell(v: f64) -> usize {
    // `as` saturates negative values to 0.
    ((v / GRID_CELL) as usize).min(GRID_N - 1)
}

impl Grid {
    fn build(circles: impl Iterator<Item = (f64, f64, f64)>) -> Grid {
        let mut cells: Vec<Vec<u32>> = vec![Vec::new(); GRID_N * GRID_N];
        for (i, (cx, cy, r)) in circles.enumerate() {
            for iy in grid_cell(cy - r)..=grid_cell(cy + r) {
                for ix in grid_cell(cx - r)..=grid_cell(cx + r) {
                    cells[iy * GRID_N + ix].push(i as u32);
                }
            }
        }
        let mut start = Vec::with_capacity(cells.len() + 1);
        let mut items = Vec::new();
        start.push(0);
        for c in &cells {
            items.extend_from_slice(c);
            start.push(items.len() as u32);
        }
        Grid { start, items }
    }

    fn get(&self, x: f64, y: f64) -> &[u32] {
        let c = grid_cell(y) * GRID_N + grid_cell(x);
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

struct Scene {
    buildings: Vec<Building>,
    trees: Vec<Tree>,
    walls: Vec<Wall>,
    /// Cumulative wall areas, for choosing a wall.
    wall_cum: Vec<f64>,
    building_grid: Grid,
    tree_grid: Grid,
}

impl Scene {
    /// Lays out buildings and trees; depends only on the seed.
    fn build(seed: u64) -> Scene {
        let mut rng = Rng::new(seed, STREAM_LAYOUT);
        let mut buildings: Vec<Building> = Vec::new();
        let mut attempts = 0;
        while buildings.len() < SCENE_BUILDINGS && attempts < 10_000 {
            attempts += 1;
            let hx = rng.range(5.0, 15.0);
            let hy = rng.range(5.0, 15.0);
            let (sin, cos) = sin_cos(rng.range(0.0, FRAC_PI_2));
            let bound = (hx * hx + hy * hy).sqrt();
            let cx = rng.range(bound + 3.0, SCENE_EXTENT - bound - 3.0);
            let cy = rng.range(bound + 3.0, SCENE_EXTENT - bound - 3.0);
            let height = rng.range(5.0, 20.0);
            let clash = buildings.iter().any(|b| {
                let (dx, dy) = (b.cx - cx, b.cy - cy);
                let gap = b.bound + bound + 5.0;
                dx * dx + dy * dy < gap * gap
            });
            if clash {
                continue;
            }
            let mut b = Building {
                cx,
                cy,
                cos,
                sin,
                hx,
                hy,
                bound,
                roof: 0.0,
            };
            // Roof above the highest of centre, corners and edge midpoints.
            let mut base = f64::MIN;
            for (u, v) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .into_iter()
                .chain([(0.0, 0.0), (0.0, -1.0), (1.0, 0.0), (0.0, 1.0), (-1.0, 0.0)])
            {
                let (x, y) = b.corner(u * hx, v * hy);
                base = base.max(terrain(x, y));
            }
            b.roof = base + height;
            buildings.push(b);
        }

        let mut trees: Vec<Tree> = Vec::new();
        let mut attempts = 0;
        while trees.len() < SCENE_TREES && attempts < 10_000 {
            attempts += 1;
            let r = rng.range(2.0, 5.0);
            let cx = rng.range(r + 1.0, SCENE_EXTENT - r - 1.0);
            let cy = rng.range(r + 1.0, SCENE_EXTENT - r - 1.0);
            let bottom = rng.range(3.5, 5.0);
            let top = rng.range(bottom + 2.5, 9.5);
            let clash = buildings.iter().any(|b| {
                let (dx, dy) = (b.cx - cx, b.cy - cy);
                let gap = b.bound + r + 1.5;
                dx * dx + dy * dy < gap * gap
            });
            if clash {
                continue;
            }
            trees.push(Tree {
                cx,
                cy,
                r,
                zc: terrain(cx, cy) + (bottom + top) / 2.0,
                az: (top - bottom) / 2.0,
            });
        }

        let mut walls = Vec::new();
        let mut wall_cum = Vec::new();
        let mut total = 0.0;
        for b in &buildings {
            let c = [
                b.corner(-b.hx, -b.hy),
                b.corner(b.hx, -b.hy),
                b.corner(b.hx, b.hy),
                b.corner(-b.hx, b.hy),
            ];
            for i in 0..4 {
                let (x0, y0) = c[i];
                let (x1, y1) = c[(i + 1) % 4];
                let (dx, dy) = (x1 - x0, y1 - y0);
                let len = (dx * dx + dy * dy).sqrt();
                let mid = terrain(x0 + dx / 2.0, y0 + dy / 2.0);
                total += len * (b.roof - mid);
                wall_cum.push(total);
                walls.push(Wall {
                    x0,
                    y0,
                    dx,
                    dy,
                    // Corners are counter-clockwise: outward normal is (dy, -dx).
                    nx: dy / len,
                    ny: -dx / len,
                    roof: b.roof,
                });
            }
        }

        let building_grid = Grid::build(buildings.iter().map(|b| (b.cx, b.cy, b.bound)));
        let tree_grid = Grid::build(trees.iter().map(|t| (t.cx, t.cy, t.r)));
        Scene {
            buildings,
            trees,
            walls,
            wall_cum,
            building_grid,
            tree_grid,
        }
    }

    fn building_at(&self, x: f64, y: f64) -> Option<&Building> {
        self.building_grid
            .get(x, y)
            .iter()
            .map(|&i| &self.buildings[i as usize])
            .find(|b| b.contains(x, y))
    }

    /// The first tree whose crown footprint contains (x, y), with `rho²`.
    fn tree_at(&self, x: f64, y: f64) -> Option<(&Tree, f64)> {
        self.tree_grid
            .get(x, y)
            .iter()
            .map(|&i| {
                let t = &self.trees[i as usize];
                (t, t.rho2(x, y))
            })
            .find(|&(_, r2)| r2 <= 1.0)
    }

    /// Height of the highest surface at (x, y): roof, crown top or terrain.
    fn top(&self, x: f64, y: f64) -> f64 {
        if let Some(b) = self.building_at(x, y) {
            b.roof
        } else if let Some((t, r2)) = self.tree_at(x, y) {
            t.zc + t.az * (1.0 - r2).sqrt()
        } else {
            terrain(x, y)
        }
    }

    fn wall_point(&self, rng: &mut Rng) -> [f64; 3] {
        let total = self.wall_cum[self.wall_cum.len() - 1];
        let u = rng.uniform() * total;
        let i = self
            .wall_cum
            .partition_point(|&w| w <= u)
            .min(self.walls.len() - 1);
        let w = &self.walls[i];
        let t = rng.uniform();
        let (x, y) = (w.x0 + t * w.dx, w.y0 + t * w.dy);
        let z = rng.range(terrain(x, y), w.roof);
        let d = rng.normal_trunc(SCENE_SD);
        scene_out(x + d * w.nx, y + d * w.ny, z)
    }

    fn xy(rng: &mut Rng) -> (f64, f64) {
        (rng.range(0.0, SCENE_EXTENT), rng.range(0.0, SCENE_EXTENT))
    }
}

impl Model for Scene {
    fn surface(&self, rng: &mut Rng) -> [f64; 3] {
        if !self.walls.is_empty() && rng.uniform() < SCENE_WALL_FRACTION {
            return self.wall_point(rng);
        }
        let (x, y) = Scene::xy(rng);
        if let Some(b) = self.building_at(x, y) {
            return scene_out(x, y, b.roof + rng.normal_trunc(SCENE_SD));
        }
        if let Some((t, r2)) = self.tree_at(x, y)
            && rng.uniform() < SCENE_CROWN_HIT
        {
            let half = t.az * (1.0 - r2).sqrt();
            return scene_out(x, y, t.zc + half * rng.range(-1.0, 1.0));
        }
        scene_out(x, y, terrain(x, y) + rng.normal_trunc(SCENE_SD))
    }

    fn outlier(&self, rng: &mut Rng) -> [f64; 3] {
        let (x, y) = Scene::xy(rng);
        scene_out(x, y, terrain(x, y) + rng.range(1.0, 100.0))
    }

    fn surface_noise(&self, rng: &mut Rng) -> [f64; 3] {
        let (x, y) = Scene::xy(rng);
        let d = rng.sign() * rng.range(0.3, 1.0);
        if let Some(b) = self.building_at(x, y) {
            return scene_out(x, y, b.roof + d);
        }
        let (h, gx, gy) = terrain_grad(x, y);
        let len = (gx * gx + gy * gy + 1.0).sqrt();
        scene_out(x - d * gx / len, y - d * gy / len, h + d / len)
    }

    fn cluster_centre(&self, rng: &mut Rng) -> [f64; 3] {
        let (x, y) = Scene::xy(rng);
        scene_out(x, y, self.top(x, y) + rng.range(5.0, 30.0))
    }

    fn ghost(&self, rng: &mut Rng) -> [f64; 3] {
        let (x, y) = Scene::xy(rng);
        scene_out(x, y, terrain(x, y) - rng.range(1.0, 5.0))
    }
}

// ===========================================================================
// LAS output
// ===========================================================================

/// Writes a generated cloud as LAS 1.2 point format 1: injected noise has class 7
/// (low noise), surface points class 1; the user-data byte holds the [`Truth`] kind
/// and GPS time the generation index. Clouds up to `shuffle_limit` points are written
/// in shuffled order (like merged tiles); larger ones are streamed in generation order.
pub fn write_synth_las(
    kind: SynthKind,
    n: usize,
    seed: u64,
    path: &Path,
    shuffle_limit: usize,
) -> Result<u64> {
    let offset = if kind == SynthKind::Scene {
        SCENE_OFFSET
    } else {
        [0.0; 3]
    };
    let h = las::new_header(1, [0.001; 3], offset);
    let temps = pointsieve_io::Temps::new();
    let mut w = las::LasWriter::with_header(path, &h, &[], &[], false, &temps)?;
    let mut rec = [0u8; 28];
    rec[14] = 1 | (1 << 3);
    let mut idx = 0u64;
    let mut put = |x: f64, y: f64, z: f64, t: Truth, w: &mut las::LasWriter| -> Result<()> {
        let q = |v: f64, o: f64| ((v - o) / 0.001).round() as i32;
        las::Format(1).set_xyz(
            &mut rec,
            [q(x, offset[0]), q(y, offset[1]), q(z, offset[2])],
        );
        rec[15] = if t.is_noise() { 7 } else { 1 };
        rec[17] = t as u8;
        rec[20..28].copy_from_slice(&(idx as f64).to_le_bytes());
        idx += 1;
        w.write(&rec)
    };
    if n <= shuffle_limit {
        let c = generate(kind, n, seed);
        for i in 0..c.len() {
            put(c.x[i], c.y[i], c.z[i], c.truth[i], &mut w)?;
        }
    } else {
        let mut err = None;
        generate_into(kind, n, seed, |x, y, z, t| {
            if err.is_none()
                && let Err(e) = put(x, y, z, t, &mut w)
            {
                err = Some(e);
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
    }
    let count = w.count();
    w.finish()?.commit()?;
    Ok(count)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise_fraction(c: &SynthCloud) -> f64 {
        c.truth.iter().filter(|t| t.is_noise()).count() as f64 / c.len() as f64
    }

    fn bits(c: &SynthCloud) -> Vec<(u64, u64, u64, u8)> {
        (0..c.len())
            .map(|i| {
                (
                    c.x[i].to_bits(),
                    c.y[i].to_bits(),
                    c.z[i].to_bits(),
                    c.truth[i] as u8,
                )
            })
            .collect()
    }

    #[test]
    fn names_roundtrip() {
        for k in SynthKind::ALL {
            assert_eq!(SynthKind::parse(k.name()), Some(k));
            assert_eq!(SynthKind::parse(&k.name().to_uppercase()), Some(k));
        }
        assert_eq!(SynthKind::parse("torus"), None);
        for (i, t) in Truth::ALL.into_iter().enumerate() {
            assert_eq!(t as usize, i);
            assert_eq!(Truth::from_u8(i as u8), Some(t));
            assert_eq!(t.is_noise(), t != Truth::Surface);
        }
        assert_eq!(Truth::from_u8(5), None);
    }

    #[test]
    fn exact_n_and_counts() {
        for k in SynthKind::ALL {
            for n in [0usize, 1, 2, 3, 7, 33, 100, 999, 10_000, 12_345] {
                let c = generate(k, n, 42);
                assert_eq!(c.len(), n);
                assert_eq!(c.y.len(), n);
                assert_eq!(c.z.len(), n);
                assert_eq!(c.truth.len(), n);
                assert_eq!(c.count_by_truth(), truth_counts(k, n), "{k:?} n={n}");
                assert_eq!(truth_counts(k, n).iter().sum::<usize>(), n);
                let mut streamed = 0;
                generate_into(k, n, 42, |_, _, _, _| streamed += 1);
                assert_eq!(streamed, n);
            }
        }
    }

    #[test]
    fn deterministic() {
        for k in SynthKind::ALL {
            let a = generate(k, 5_000, 7);
            let b = generate(k, 5_000, 7);
            assert_eq!(bits(&a), bits(&b));
            let c = generate(k, 5_000, 8);
            assert_ne!(bits(&a), bits(&c));
            // Shuffle is a permutation of the ordered output.
            let o = generate_ordered(k, 5_000, 7);
            let mut sa = bits(&a);
            let mut so = bits(&o);
            assert_ne!(sa, so);
            sa.sort_unstable();
            so.sort_unstable();
            assert_eq!(sa, so);
        }
    }

    /// FNV-1a over the bit patterns of every record.
    fn fingerprint(c: &SynthCloud) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for (x, y, z, t) in bits(c) {
            for v in [x, y, z, u64::from(t)] {
                h ^= v;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        h
    }

    #[test]
    fn golden_values() {
        // Pins the exact output: a failure here means the same (kind, n,
        // seed) no longer reproduces earlier files, on this machine or
        // across machines.
        let expected = [
            (SynthKind::Plane, 0xe097_308c_5c01_fdb7),
            (SynthKind::Cylinder, 0x9ea2_c1aa_1b30_449b),
            (SynthKind::Sphere, 0x6c82_511c_4b08_7485),
            (SynthKind::Scene, 0x68fb_5be4_4dbf_5ff8),
        ];
        for (k, h) in expected {
            let got = fingerprint(&generate(k, 1_000, 1));
            assert_eq!(got, h, "{k:?}: {got:#018x}");
        }
    }

    #[test]
    fn streaming_matches_ordered() {
        for k in SynthKind::ALL {
            let o = generate_ordered(k, 3_000, 3);
            let mut i = 0;
            generate_into(k, 3_000, 3, |x, y, z, t| {
                assert_eq!(x.to_bits(), o.x[i].to_bits());
                assert_eq!(y.to_bits(), o.y[i].to_bits());
                assert_eq!(z.to_bits(), o.z[i].to_bits());
                assert_eq!(t, o.truth[i]);
                i += 1;
            });
            assert_eq!(i, 3_000);
        }
    }

    #[test]
    fn noise_fraction_in_range() {
        let ranges = [
            (SynthKind::Plane, 0.02, 0.03),
            (SynthKind::Cylinder, 0.04, 0.06),
            (SynthKind::Sphere, 0.04, 0.06),
            (SynthKind::Scene, 0.02, 0.04),
        ];
        for (k, lo, hi) in ranges {
            for n in [10_000, 100_000] {
                let f = noise_fraction(&generate(k, n, 11));
                assert!(f >= lo && f <= hi, "{k:?} n={n}: {f}");
            }
        }
        let c = generate(SynthKind::Scene, 100_000, 1).count_by_truth();
        assert!(c.iter().all(|&v| v > 0), "scene has every class: {c:?}");
    }

    #[test]
    fn no_nan() {
        for k in SynthKind::ALL {
            let c = generate(k, 50_000, 5);
            for i in 0..c.len() {
                assert!(c.x[i].is_finite() && c.y[i].is_finite() && c.z[i].is_finite());
            }
        }
    }

    #[test]
    fn cylinder_geometry() {
        let c = generate(SynthKind::Cylinder, 10_000, 9);
        let t = c.cylinder.expect("cylinder truth");
        assert_eq!(t.centre, [0.0, 0.0, 2.0]);
        assert_eq!(t.axis, [0.0, 0.0, 1.0]);
        assert_eq!(t.radius, 1.0);
        assert_eq!(t.height, 4.0);
        let mut sum = 0.0;
        let mut m = 0usize;
        for i in 0..c.len() {
            let r = c.x[i].hypot(c.y[i]);
            match c.truth[i] {
                Truth::Surface => {
                    assert!((r - 1.0).abs() <= 0.05, "r = {r}");
                    assert!((0.0..=4.0).contains(&c.z[i]));
                    sum += (r - 1.0) * (r - 1.0);
                    m += 1;
                }
                Truth::SurfaceNoise => {
                    let d = (r - 1.0).abs();
                    assert!((0.05..=0.3 + 1e-12).contains(&d), "d = {d}");
                }
                Truth::UniformOutlier => {
                    assert!(c.x[i].abs() <= 2.0 && c.y[i].abs() <= 2.0);
                    assert!((-1.0..=5.0).contains(&c.z[i]));
                }
                t => panic!("unexpected class {t:?}"),
            }
        }
        let sd = (sum / m as f64).sqrt();
        assert!((0.009..0.011).contains(&sd), "sd = {sd}");
        assert!(generate(SynthKind::Plane, 10, 1).cylinder.is_none());
    }

    #[test]
    fn sphere_geometry() {
        let c = generate(SynthKind::Sphere, 20_000, 9);
        for i in 0..c.len() {
            let r = (c.x[i] * c.x[i] + c.y[i] * c.y[i] + (c.z[i] - 5.0) * (c.z[i] - 5.0)).sqrt();
            match c.truth[i] {
                Truth::Surface => assert!((r - 5.0).abs() <= 0.05, "r = {r}"),
                Truth::SurfaceNoise => assert!((r - 5.0).abs() >= 0.05 - 1e-9),
                Truth::Cluster => assert!(r >= 5.5 - CLUSTER_RADIUS - 1e-9),
                _ => {}
            }
        }
    }

    #[test]
    fn plane_geometry() {
        let c = generate(SynthKind::Plane, 20_000, 4);
        let p = Plane::build();
        for i in 0..c.len() {
            let d = (c.z[i] - Plane::height(c.x[i], c.y[i])) * p.normal[2];
            assert!(c.x[i] >= -1.0 && c.x[i] <= 101.0 && c.z[i] >= 0.0);
            match c.truth[i] {
                Truth::Surface => assert!(d.abs() <= 0.04 + 1e-9),
                Truth::SurfaceNoise => assert!(d.abs() >= 0.3 - 1e-9 && d.abs() <= 1.0 + 1e-9),
                Truth::Cluster => assert!(d >= 5.0 - 0.2),
                _ => {}
            }
        }
    }

    #[test]
    fn scene_layout_and_density() {
        let n = 400_000;
        let c = generate(SynthKind::Scene, n, 2);
        let mut quad = [0usize; 4];
        for i in 0..c.len() {
            let (x, y, z) = (
                c.x[i] - SCENE_OFFSET[0],
                c.y[i] - SCENE_OFFSET[1],
                c.z[i] - SCENE_OFFSET[2],
            );
            assert!(c.x[i] > 0.0 && c.y[i] > 0.0 && c.z[i] > 0.0);
            assert!((-1.0..=201.0).contains(&x) && (-1.0..=201.0).contains(&y));
            let h = terrain(x.clamp(0.0, 200.0), y.clamp(0.0, 200.0));
            assert!((0.0..=10.0).contains(&h));
            match c.truth[i] {
                Truth::Ghost => assert!(z <= h - 1.0 + 1e-9 && z >= h - 5.0 - 1e-9),
                Truth::UniformOutlier => assert!(z >= h + 1.0 - 1e-9 && z <= h + 100.0),
                Truth::Surface => {
                    assert!(z >= h - 0.1 && z <= 10.0 + 20.0 + 0.1, "z = {z}");
                    quad[usize::from(x >= 100.0) + 2 * usize::from(y >= 100.0)] += 1;
                }
                _ => {}
            }
        }
        let mean = quad.iter().sum::<usize>() as f64 / 4.0;
        for q in quad {
            assert!((q as f64 - mean).abs() < 0.1 * mean, "{quad:?}");
        }
        let s = Scene::build(2);
        assert_eq!(s.buildings.len(), SCENE_BUILDINGS);
        assert!(s.trees.len() >= SCENE_TREES / 2);
        for b in &s.buildings {
            let above = b.roof - terrain(b.cx, b.cy);
            assert!((5.0..=25.0).contains(&above), "{above}");
        }
    }

    #[test]
    fn surface_prefix_independent_of_n() {
        // Extent fixed, density grows with n: the surface stream of a small
        // cloud is a prefix of that of a larger one with the same seed.
        for k in SynthKind::ALL {
            let a = generate_ordered(k, 2_000, 6);
            let b = generate_ordered(k, 20_000, 6);
            let sa: Vec<_> = (0..a.len())
                .filter(|&i| a.truth[i] == Truth::Surface)
                .collect();
            let sb: Vec<_> = (0..b.len())
                .filter(|&i| b.truth[i] == Truth::Surface)
                .collect();
            for (&i, &j) in sa.iter().zip(sb.iter()) {
                assert_eq!(a.x[i].to_bits(), b.x[j].to_bits());
                assert_eq!(a.z[i].to_bits(), b.z[j].to_bits());
            }
        }
    }

    #[test]
    fn clusters_are_small_and_dense() {
        let c = generate_ordered(SynthKind::Plane, 200_000, 1);
        let pts: Vec<[f64; 3]> = (0..c.len())
            .filter(|&i| c.truth[i] == Truth::Cluster)
            .map(|i| [c.x[i], c.y[i], c.z[i]])
            .collect();
        assert_eq!(pts.len(), truth_counts(SynthKind::Plane, 200_000)[2]);
        // Each cluster point has at least 4 others within 0.3 m.
        for p in &pts {
            let near = pts
                .iter()
                .filter(|q| {
                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                    d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= 0.09
                })
                .count();
            assert!(near >= CLUSTER_MIN, "{near}");
        }
    }
}
