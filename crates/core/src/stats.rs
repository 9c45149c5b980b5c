//! Exact, order-independent accumulators for the global statistics of a pass.
//!
//! Every value is rounded once to a fixed-point integer (a unit chosen from the
//! cloud's extent, so it is the same whatever the chunking), and the integers are
//! summed exactly. Integer addition is associative, so the merged ε, m and σ are
//! bit-identical for any chunk plan, thread count and merge order.

/// Fixed-point scale: values are stored as integer multiples of `unit`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixedPoint {
    /// Size of one integer step, in coordinate units.
    pub unit: f64,
}

impl FixedPoint {
    /// A unit of 2⁻⁴⁰ of the cloud's diagonal (rounded to a power of two): distances up
    /// to 2²² diagonals fit in 62 bits, and resolution is far below any scanner's.
    pub fn for_extent(diagonal: f64) -> FixedPoint {
        let d = if diagonal.is_finite() && diagonal > 0.0 {
            diagonal
        } else {
            1.0
        };
        FixedPoint {
            unit: 2f64.powi(d.log2().ceil() as i32 - 40),
        }
    }

    /// The value as a non-negative integer (saturating: larger values are absurd).
    #[inline]
    pub fn quantise(&self, v: f64) -> u64 {
        let q = (v / self.unit).round();
        if q.is_nan() || q <= 0.0 {
            0
        } else if q >= (1u64 << 62) as f64 {
            1u64 << 62
        } else {
            q as u64
        }
    }
}

/// Exact sums of n, Σq and Σq² for non-negative fixed-point values q.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Moments {
    /// Number of values.
    pub n: u64,
    /// Σq.
    pub sum: u128,
    /// Σq² as a 256-bit integer (high, low).
    pub sum_sq: (u128, u128),
}

impl Moments {
    /// Adds one quantised value.
    #[inline]
    pub fn push(&mut self, q: u64) {
        self.n += 1;
        self.sum += q as u128;
        let sq = (q as u128) * (q as u128);
        let (lo, carry) = self.sum_sq.1.overflowing_add(sq);
        self.sum_sq.1 = lo;
        self.sum_sq.0 += carry as u128;
    }

    /// Merges another accumulator (exact, commutative, associative).
    pub fn merge(&mut self, o: &Moments) {
        self.n += o.n;
        self.sum += o.sum;
        let (lo, carry) = self.sum_sq.1.overflowing_add(o.sum_sq.1);
        self.sum_sq.1 = lo;
        self.sum_sq.0 += o.sum_sq.0 + carry as u128;
    }

    /// Mean in coordinate units (0 for no values).
    pub fn mean(&self, fp: &FixedPoint) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        self.sum as f64 / self.n as f64 * fp.unit
    }

    /// Population standard deviation in coordinate units.
    pub fn std_dev(&self, fp: &FixedPoint) -> f64 {
        if self.n == 0 {
            return 0.0;
        }
        let n = self.n as f64;
        let mean_q = self.sum as f64 / n;
        let sq = self.sum_sq.0 as f64 * 2f64.powi(128) + self.sum_sq.1 as f64;
        let var_q = (sq / n - mean_q * mean_q).max(0.0);
        var_q.sqrt() * fp.unit
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_order_does_not_matter() {
        let fp = FixedPoint::for_extent(123.4);
        let vals: Vec<f64> = (0..10_000)
            .map(|i| ((i as f64 * 0.618_033_988_7).fract() * 7.0).powi(3))
            .collect();
        let mut whole = Moments::default();
        for &v in &vals {
            whole.push(fp.quantise(v));
        }
        // Split into uneven parts, merge in reverse and in a shuffled order.
        for parts in [3usize, 17, 1000] {
            let mut accs: Vec<Moments> = vals
                .chunks(vals.len() / parts + 1)
                .map(|c| {
                    let mut m = Moments::default();
                    c.iter().for_each(|&v| m.push(fp.quantise(v)));
                    m
                })
                .collect();
            accs.reverse();
            let mut merged = Moments::default();
            for a in accs.iter().step_by(2).chain(accs.iter().skip(1).step_by(2)) {
                merged.merge(a);
            }
            assert_eq!(merged, whole);
            assert_eq!(
                merged.mean(&fp).to_bits(),
                whole.mean(&fp).to_bits(),
                "bitwise"
            );
        }
        let m: f64 = vals.iter().sum::<f64>() / vals.len() as f64;
        let s = (vals.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / vals.len() as f64).sqrt();
        assert!((whole.mean(&fp) - m).abs() < 1e-9 * m);
        assert!((whole.std_dev(&fp) - s).abs() < 1e-9 * s);
    }

    #[test]
    fn large_values_do_not_overflow() {
        let mut m = Moments::default();
        for _ in 0..1000 {
            m.push(1u64 << 62);
        }
        // 1000 · 2¹²⁴ = 62.5 · 2¹²⁸
        assert_eq!(m.sum_sq, (62, 1u128 << 127));
        let fp = FixedPoint { unit: 1.0 };
        assert!((m.mean(&fp) - 2f64.powi(62)).abs() < 1.0);
        assert!(m.std_dev(&fp) < 2f64.powi(40));
    }
}
