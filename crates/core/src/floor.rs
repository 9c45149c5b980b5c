//! The threshold floor: a pass's threshold is at least the mean score plus half a
//! *quantum*, the coordinate step of the cloud (T ≥ m + quantum/2, `docs/method.md`), so
//! that scores which differ only by the rounding of the stored coordinates remove
//! nothing. The quantum is the one name for that step everywhere: the inputs'
//! readers give their coordinate step at a magnitude, this module makes the quantum of it.

use crate::stats::FixedPoint;

/// 4 ulps of a float with `mantissa` explicit bits (f32: 23, f64: 52) at magnitude
/// `max_abs`: the coordinate step of coordinates stored in that type, so that half of
/// it, two ulps, is what such coordinates can tell apart.
pub fn float_step(max_abs: f64, mantissa: i32) -> f64 {
    let m = max_abs.abs().max(f64::MIN_POSITIVE);
    4.0 * 2f64.powi(m.log2().floor() as i32 - mantissa)
}

/// The quantum of a cloud with bounds `lo`..`hi` and bounding-box `diagonal`:
/// `step(max |coordinate|)` (the coarsest coordinate step of its inputs at that
/// magnitude), and at least two units of the exact merges (2⁻³⁹ of the diagonal,
/// rounded), so that a pass whose σ is 0 after the merge, every score equal to its
/// unit, removes nothing.
pub fn quantum(lo: [f64; 3], hi: [f64; 3], diagonal: f64, step: impl FnOnce(f64) -> f64) -> f64 {
    let max_abs = (0..3).fold(0.0f64, |m, a| m.max(lo[a].abs()).max(hi[a].abs()));
    let unit = FixedPoint::for_extent(diagonal).unit;
    step(max_abs).max(2.0 * unit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_step_is_four_ulps() {
        assert_eq!(float_step(1.0, 52), 4.0 * f64::EPSILON);
        assert_eq!(float_step(1000.0, 52), 4.0 * (512.0 * f64::EPSILON));
        assert_eq!(float_step(1.0, 23), 4.0 * f32::EPSILON as f64);
        assert!(float_step(0.0, 52) > 0.0);
    }

    #[test]
    fn quantum_is_at_least_two_units() {
        let unit = FixedPoint::for_extent(10.0).unit;
        assert_eq!(quantum([0.0; 3], [10.0; 3], 10.0, |_| 0.0), 2.0 * unit);
        assert_eq!(quantum([0.0; 3], [10.0; 3], 10.0, |_| 0.01), 0.01);
        // The step is asked at the largest |coordinate|, lower corner included.
        let at = std::cell::Cell::new(0.0);
        quantum([-50.0, 0.0, 0.0], [10.0; 3], 10.0, |m| {
            at.set(m);
            1.0
        });
        assert_eq!(at.get(), 50.0);
    }
}
