//! The generator's deterministic random numbers (xoshiro256** seeded by splitmix64) and
//! the elementary functions it uses, written with basic IEEE operations only so that a
//! seed gives the same cloud on every platform and compiler.

use std::f64::consts::{FRAC_2_PI, FRAC_PI_2, LN_2, SQRT_2, TAU};

// ===========================================================================
// Deterministic PRNG
// ===========================================================================

pub(super) fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// xoshiro256** with a cached second Box–Muller deviate.
pub(super) struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

pub(super) const INV_2_53: f64 = 1.0 / (1u64 << 53) as f64;

impl Rng {
    /// A generator for `(seed, stream)`; distinct streams are independent.
    pub(super) fn new(seed: u64, stream: u64) -> Rng {
        let mut t = stream;
        let mut sm = seed ^ splitmix64(&mut t);
        let s = [
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
            splitmix64(&mut sm),
        ];
        Rng { s, spare: None }
    }

    pub(super) fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)`, 53 random bits.
    pub(super) fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * INV_2_53
    }

    /// Uniform in `[a, b)`.
    pub(super) fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.uniform()
    }

    /// +1 or -1 with equal probability.
    pub(super) fn sign(&mut self) -> f64 {
        if self.next_u64() >> 63 == 0 {
            1.0
        } else {
            -1.0
        }
    }

    /// Uniform integer in `[0, n)` (Lemire's unbiased multiply-shift), `n > 0`.
    pub(super) fn below(&mut self, n: u64) -> u64 {
        let mut m = u128::from(self.next_u64()) * u128::from(n);
        if (m as u64) < n {
            let threshold = n.wrapping_neg() % n;
            while (m as u64) < threshold {
                m = u128::from(self.next_u64()) * u128::from(n);
            }
        }
        (m >> 64) as u64
    }

    /// Standard normal deviate (Box–Muller, both deviates used).
    pub(super) fn normal(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // u1 in (0, 1] so that ln is finite.
        let u1 = ((self.next_u64() >> 11) + 1) as f64 * INV_2_53;
        let u2 = self.uniform();
        let r = (-2.0 * ln(u1)).sqrt();
        let (s, c) = sin_cos(TAU * u2);
        self.spare = Some(r * s);
        r * c
    }

    /// Normal deviate with standard deviation `sd`, truncated at 4 sd.
    pub(super) fn normal_trunc(&mut self, sd: f64) -> f64 {
        loop {
            let z = self.normal();
            if z.abs() <= 4.0 {
                return z * sd;
            }
        }
    }

    /// Uniform point in a ball of radius `r` (rejection from the cube).
    pub(super) fn in_ball(&mut self, r: f64) -> [f64; 3] {
        loop {
            let p = [
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
                self.range(-1.0, 1.0),
            ];
            if p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= 1.0 {
                return [r * p[0], r * p[1], r * p[2]];
            }
        }
    }

    /// Uniform direction on the unit sphere.
    pub(super) fn unit_vector(&mut self) -> [f64; 3] {
        let z = self.range(-1.0, 1.0);
        let (s, c) = sin_cos(TAU * self.uniform());
        let rho = (1.0 - z * z).max(0.0).sqrt();
        [rho * c, rho * s, z]
    }
}

// ===========================================================================
// Portable elementary functions (basic IEEE operations only)
// ===========================================================================

pub(super) const PIO2_HI: f64 = FRAC_PI_2;
/// `pi/2 - PIO2_HI`.
pub(super) const PIO2_LO: f64 = 6.123_233_995_736_766e-17;

/// `1.5 * 2^52`: adding and subtracting it rounds to an integer.
pub(super) const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;

pub(super) const SIN_C: [f64; 8] = [
    -1.0 / 6.0,
    1.0 / 120.0,
    -1.0 / 5_040.0,
    1.0 / 362_880.0,
    -1.0 / 39_916_800.0,
    1.0 / 6_227_020_800.0,
    -1.0 / 1_307_674_368_000.0,
    1.0 / 355_687_428_096_000.0,
];

pub(super) const COS_C: [f64; 8] = [
    -1.0 / 2.0,
    1.0 / 24.0,
    -1.0 / 720.0,
    1.0 / 40_320.0,
    -1.0 / 3_628_800.0,
    1.0 / 479_001_600.0,
    -1.0 / 87_178_291_200.0,
    1.0 / 20_922_789_888_000.0,
];

/// `(sin x, cos x)` for moderate `|x|` (accurate to ~1e-15 for `|x| < 1e6`;
/// meaningless beyond `2^51`).
pub(super) fn sin_cos(x: f64) -> (f64, f64) {
    // Round to nearest (ties to even) with the 1.5 * 2^52 trick: exact IEEE
    // arithmetic, valid for |x| < 2^51, and not a libm call.
    let k = (x * FRAC_2_PI + ROUND_MAGIC) - ROUND_MAGIC;
    let r = (x - k * PIO2_HI) - k * PIO2_LO;
    let r2 = r * r;
    let mut ps = 0.0;
    for &c in SIN_C.iter().rev() {
        ps = ps * r2 + c;
    }
    let mut pc = 0.0;
    for &c in COS_C.iter().rev() {
        pc = pc * r2 + c;
    }
    let s = r + r * r2 * ps;
    let c = 1.0 + r2 * pc;
    // Quadrant select without branches (the quadrant is random here).
    let q = ((k as i64) & 3) as usize;
    let v = [s, c, -s, -c];
    (v[q], v[(q + 1) & 3])
}

/// Natural logarithm for positive normal `x`.
pub(super) fn ln(x: f64) -> f64 {
    let bits = x.to_bits();
    let mut e = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    if m > SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    // ln m = 2 atanh(s), |s| <= 0.1716.
    let s = (m - 1.0) / (m + 1.0);
    let s2 = s * s;
    let mut p = 0.0;
    for k in (0..10).rev() {
        p = p * s2 + 1.0 / f64::from(2 * k + 1);
    }
    e as f64 * LN_2 + 2.0 * s * p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elementary_functions() {
        for i in -2000..2000 {
            let x = i as f64 * 0.37;
            let (s, c) = sin_cos(x);
            assert!((s - x.sin()).abs() < 1e-13, "sin {x}");
            assert!((c - x.cos()).abs() < 1e-13, "cos {x}");
        }
        for i in 1..2000 {
            let x = i as f64 * 1e-3;
            assert!((ln(x) - x.ln()).abs() < 1e-14, "ln {x}");
        }
        assert!((ln(INV_2_53) - INV_2_53.ln()).abs() < 1e-13);
        assert_eq!(ln(1.0), 0.0);
    }

    #[test]
    fn normal_moments() {
        let mut r = Rng::new(1, 1);
        let m = 200_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..m {
            let z = r.normal();
            s1 += z;
            s2 += z * z;
        }
        let mean = s1 / m as f64;
        let var = s2 / m as f64 - mean * mean;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
    }
}
