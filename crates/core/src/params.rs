//! Detector parameters: one type per method, each validated once before any I/O.
//! Nothing downstream re-validates. A refusal names the parameter ([`Field`]); the
//! front ends spell it as their users write it (a CLI flag, a Python keyword).

/// A parameter, as a refusal names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// Neighbours per point.
    K,
    /// λ of the smoother.
    Lambda,
    /// μ of the smoother.
    Mu,
    /// Smoothing iterations.
    Iterations,
    /// The threshold coefficient c.
    Sigma,
    /// a of the adaptive rule's ε floor.
    EpsFloor,
    /// Radius R.
    Radius,
    /// Minimum neighbours M.
    MinNeighbours,
    /// Maximum passes.
    Passes,
}

impl Field {
    /// The parameter's name in the code and the method description (`eps_floor`).
    pub fn name(self) -> &'static str {
        match self {
            Field::K => "k",
            Field::Lambda => "lambda",
            Field::Mu => "mu",
            Field::Iterations => "iterations",
            Field::Sigma => "sigma",
            Field::EpsFloor => "eps_floor",
            Field::Radius => "radius",
            Field::MinNeighbours => "min_neighbours",
            Field::Passes => "passes",
        }
    }
}

/// A parameter out of its range: which one, and why (without the parameter's name).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}: {msg}", field.name())]
pub struct Invalid {
    /// The parameter.
    pub field: Field,
    /// What is wrong with its value.
    pub msg: String,
}

/// The low-pass smoother of the shift method.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Smoother {
    /// λ/μ (Taubin): λ step then μ step, N times.
    Taubin,
    /// Plain Laplacian (Gaussian): λ step N times (μ = 0).
    Laplacian,
}

/// How the shift is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShiftKind {
    /// Along the PCA normal of the smoothed neighbourhood.
    Normal,
    /// The full displacement |x − p|.
    Full,
}

/// How the shift method judges each pass's scores.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShiftRule {
    /// The paper's rule exactly (`docs/method.md`): T = m + c·σ in every pass (c defaults
    /// to 2), no cluster step.
    Paper,
    /// The default: a cluster pass first (small, detached, undense components of the
    /// mutual k-NN graph are removed whole), then shift passes with
    /// T = max(m + c·σ, a·ε) (c defaults to 3): the ε floor stops the Gaussian cut
    /// from eating into clean but rough surfaces when there is no noise left.
    Adaptive {
        /// a in T ≥ a·ε.
        eps_floor: f64,
        /// Run the cluster pass.
        clusters: bool,
    },
}

impl ShiftRule {
    /// The default rule's ε floor (measured: BENCHMARKS.md, quality).
    pub const EPS_FLOOR: f64 = 0.8;

    /// The default rule.
    pub fn adaptive() -> ShiftRule {
        ShiftRule::Adaptive {
            eps_floor: Self::EPS_FLOOR,
            clusters: true,
        }
    }

    /// The default c of this rule.
    pub fn default_sigma(&self) -> f64 {
        match self {
            ShiftRule::Paper => 2.0,
            ShiftRule::Adaptive { .. } => 3.0,
        }
    }
}

/// The paper's method: shift after low-pass smoothing, a threshold on the shifts
/// (the paper's rule, `docs/method.md`, or the adaptive rule by default).
#[derive(Debug, Clone, PartialEq)]
pub struct ShiftParams {
    /// Neighbours per point.
    pub k: usize,
    /// λ (0 < λ < 1).
    pub lambda: f64,
    /// μ (−1 < μ < −λ).
    pub mu: f64,
    /// Smoothing iterations N.
    pub iterations: usize,
    /// Threshold coefficient c in T = m + c·σ.
    pub sigma: f64,
    /// Shift measure.
    pub shift: ShiftKind,
    /// Smoother.
    pub smoother: Smoother,
    /// How the scores are judged.
    pub rule: ShiftRule,
}

impl Default for ShiftParams {
    /// The default run: the adaptive rule.
    fn default() -> ShiftParams {
        ShiftParams {
            sigma: ShiftRule::adaptive().default_sigma(),
            rule: ShiftRule::adaptive(),
            ..ShiftParams::paper()
        }
    }
}

impl ShiftParams {
    /// The paper's parameters (`docs/method.md`): k 10, λ 0.5, μ −0.53, N 10, c 2, the
    /// paper's threshold.
    pub fn paper() -> ShiftParams {
        ShiftParams {
            k: 10,
            lambda: 0.5,
            mu: -0.53,
            iterations: 10,
            sigma: 2.0,
            shift: ShiftKind::Normal,
            smoother: Smoother::Taubin,
            rule: ShiftRule::Paper,
        }
    }
}

/// Statistical outlier removal: mean k-NN distance above m + c·σ (as PCL, Open3D, PDAL).
#[derive(Debug, Clone, PartialEq)]
pub struct SorParams {
    /// Neighbours per point.
    pub k: usize,
    /// Threshold coefficient c.
    pub sigma: f64,
}

impl Default for SorParams {
    fn default() -> SorParams {
        SorParams { k: 10, sigma: 2.0 }
    }
}

/// Radius outlier removal: fewer than M other points within R.
#[derive(Debug, Clone, PartialEq)]
pub struct RadiusParams {
    /// Radius R.
    pub radius: f64,
    /// Minimum neighbours M.
    pub min_neighbours: usize,
}

impl Default for RadiusParams {
    fn default() -> RadiusParams {
        RadiusParams {
            radius: 1.0,
            min_neighbours: 2,
        }
    }
}

/// The detector of a run with its own parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    /// The paper's shift method.
    Shift(ShiftParams),
    /// Statistical outlier removal.
    Sor(SorParams),
    /// Radius outlier removal.
    Radius(RadiusParams),
}

impl Method {
    /// The name users give to `--method`.
    pub fn name(&self) -> &'static str {
        match self {
            Method::Shift(_) => "shift",
            Method::Sor(_) => "sor",
            Method::Radius(_) => "radius",
        }
    }

    /// Neighbours per point, for the methods that use k-NN.
    pub fn k(&self) -> Option<usize> {
        match self {
            Method::Shift(p) => Some(p.k),
            Method::Sor(p) => Some(p.k),
            Method::Radius(_) => None,
        }
    }

    /// Passes a run makes when the user does not say: 3 for the shift method; 1 for
    /// SOR and radius, as PCL, Open3D and PDAL run them.
    pub fn default_passes(&self) -> usize {
        match self {
            Method::Shift(_) => 3,
            Method::Sor(_) | Method::Radius(_) => 1,
        }
    }
}

/// Parameters of the detector, validated.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Detector and its parameters.
    pub method: Method,
    /// Maximum passes.
    pub passes: usize,
}

impl Default for Params {
    fn default() -> Params {
        Params {
            method: Method::Shift(ShiftParams::default()),
            passes: 3,
        }
    }
}

fn bad(field: Field, msg: String) -> Result<(), Invalid> {
    Err(Invalid { field, msg })
}

fn check_k(k: usize) -> Result<(), Invalid> {
    if !(1..=1000).contains(&k) {
        return bad(Field::K, format!("must be in 1..=1000, got {k}"));
    }
    Ok(())
}

fn check_sigma(sigma: f64) -> Result<(), Invalid> {
    if !(sigma > 0.0 && sigma.is_finite()) {
        return bad(
            Field::Sigma,
            format!("must be a finite number > 0, got {sigma}"),
        );
    }
    Ok(())
}

impl ShiftParams {
    /// Checks every value against its allowed range; the error names the parameter.
    pub fn validate(&self) -> Result<(), Invalid> {
        check_k(self.k)?;
        if !(self.lambda > 0.0 && self.lambda < 1.0) {
            return bad(
                Field::Lambda,
                format!("must satisfy 0 < λ < 1, got {}", self.lambda),
            );
        }
        if self.smoother == Smoother::Taubin && !(self.mu < -self.lambda && self.mu > -1.0) {
            return bad(
                Field::Mu,
                format!(
                    "must satisfy -1 < μ < -λ = {}, got {}",
                    -self.lambda, self.mu
                ),
            );
        }
        if self.iterations < 1 || self.iterations > 10_000 {
            return bad(
                Field::Iterations,
                format!("must be in 1..=10000, got {}", self.iterations),
            );
        }
        check_sigma(self.sigma)?;
        if let ShiftRule::Adaptive { eps_floor, .. } = self.rule
            && !(eps_floor >= 0.0 && eps_floor.is_finite())
        {
            return bad(
                Field::EpsFloor,
                format!("must be a finite number >= 0, got {eps_floor}"),
            );
        }
        Ok(())
    }

    /// The step factors of the smoother, in order.
    pub fn factors(&self) -> Vec<f64> {
        crate::smooth::factors(
            self.smoother == Smoother::Taubin,
            self.lambda,
            self.mu,
            self.iterations,
        )
    }

    /// Smoothing steps (each widens the dependency radius by one neighbour hop).
    pub fn steps(&self) -> usize {
        match self.smoother {
            Smoother::Taubin => 2 * self.iterations,
            Smoother::Laplacian => self.iterations,
        }
    }
}

impl SorParams {
    /// Checks every value against its allowed range; the error names the parameter.
    pub fn validate(&self) -> Result<(), Invalid> {
        check_k(self.k)?;
        check_sigma(self.sigma)
    }
}

impl RadiusParams {
    /// Checks every value against its allowed range; the error names the parameter.
    pub fn validate(&self) -> Result<(), Invalid> {
        if !(self.radius > 0.0 && self.radius.is_finite()) {
            return bad(
                Field::Radius,
                format!("must be a finite number > 0, got {}", self.radius),
            );
        }
        if self.min_neighbours < 1 {
            return bad(Field::MinNeighbours, "must be at least 1".into());
        }
        Ok(())
    }
}

impl Params {
    /// Checks the method's parameters and the pass count; the error names the parameter.
    pub fn validate(&self) -> Result<(), Invalid> {
        match &self.method {
            Method::Shift(p) => p.validate()?,
            Method::Sor(p) => p.validate()?,
            Method::Radius(p) => p.validate()?,
        }
        if self.passes < 1 || self.passes > 100 {
            return bad(
                Field::Passes,
                format!("must be in 1..=100, got {}", self.passes),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_are_checked_and_named() {
        let ok = ShiftParams::paper();
        assert!(ok.validate().is_ok());
        assert!(ShiftParams::default().validate().is_ok());
        for (p, field) in [
            (ShiftParams { k: 0, ..ok.clone() }, Field::K),
            (
                ShiftParams {
                    lambda: 1.0,
                    ..ok.clone()
                },
                Field::Lambda,
            ),
            (
                ShiftParams {
                    mu: -0.4,
                    ..ok.clone()
                },
                Field::Mu,
            ),
            (
                ShiftParams {
                    sigma: 0.0,
                    ..ok.clone()
                },
                Field::Sigma,
            ),
            (
                ShiftParams {
                    iterations: 0,
                    ..ok.clone()
                },
                Field::Iterations,
            ),
        ] {
            let e = p.validate().unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        let e = Params {
            passes: 0,
            ..Params::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, Field::Passes, "{e}");
        let e = SorParams {
            k: 2000,
            sigma: 1.0,
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, Field::K, "{e}");
        let e = RadiusParams {
            radius: -1.0,
            min_neighbours: 2,
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, Field::Radius, "{e}");
    }

    /// A radius run does not validate the shift method's values, and vice versa: each
    /// method owns its parameters.
    #[test]
    fn each_method_validates_only_its_own() {
        let p = Params {
            method: Method::Radius(RadiusParams::default()),
            passes: 1,
        };
        assert!(p.validate().is_ok());
    }
}
