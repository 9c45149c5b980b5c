//! The denoise options, declared once: name, value, default, range, the methods or rules
//! an option applies to, its help line, and which front ends take it. The CLI builds its
//! help text and its defaults from [`OPTIONS`]; the Python module takes its keywords from
//! it; a test (`tests/options.rs`) checks docs/cli.md's options table and
//! `pointsieve denoise --help` against it, and the unit tests below check the defaults
//! against the code that applies them.

/// Which front ends take an option.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fronts {
    /// A flag of `pointsieve denoise`.
    pub cli: bool,
    /// A keyword of the Python `denoise` (coordinates in memory).
    pub points: bool,
    /// A keyword of the Python `denoise_files` (the CLI's denoise on files).
    pub files: bool,
}

/// Every front end.
const ALL: Fronts = Fronts {
    cli: true,
    points: true,
    files: true,
};
/// The CLI and `denoise_files`: options about files.
const FILES: Fronts = Fronts {
    cli: true,
    points: false,
    files: true,
};
/// Python's in-memory `denoise` only.
const POINTS: Fronts = Fronts {
    cli: false,
    points: true,
    files: false,
};

/// One option.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Opt {
    /// The flag without its dashes (`eps-floor`); the Python keyword is this with
    /// underscores ([`Opt::keyword`]).
    pub name: &'static str,
    /// The value as the docs show it (`N`, `shift|sor|radius`); `None` for a switch.
    pub value: Option<&'static str>,
    /// The default in short (what docs/cli.md's table shows); `None`: not given.
    pub default: Option<&'static str>,
    /// The default as the help line words it, when longer than [`Opt::default`].
    pub default_help: Option<&'static str>,
    /// clap applies the default itself (and shows it as `[default: …]`); otherwise
    /// the configuration applies it when the option is not given.
    pub clap_default: bool,
    /// The values accepted, as the help line shows them (`1..=1000`).
    pub range: Option<&'static str>,
    /// The methods or rules it applies to (`shift, sor`); empty: every run.
    pub applies: &'static str,
    /// The help line, without the range, the methods and the default.
    pub help: &'static str,
    /// Which front ends take it.
    pub fronts: Fronts,
}

impl Opt {
    /// The CLI flag (`--eps-floor`).
    pub fn flag(&self) -> String {
        format!("--{}", self.name)
    }

    /// The Python keyword (`eps_floor`; `lambda_` and `class_`, Python's reserved words).
    pub fn keyword(&self) -> String {
        let k = self.name.replace('-', "_");
        if matches!(k.as_str(), "lambda" | "class") {
            k + "_"
        } else {
            k
        }
    }

    /// The Python keywords that set it: [`Opt::keyword`], and the bare name where that
    /// differs (`lambda` given through `**dict`).
    pub fn keywords(&self) -> Vec<String> {
        let k = self.keyword();
        let bare = self.name.replace('-', "_");
        if k == bare { vec![k] } else { vec![k, bare] }
    }

    /// The CLI's help line: the help, then the range in parentheses and the methods and
    /// default in brackets (a default clap shows itself is left to clap). No final
    /// period, as clap drops it from a one-sentence doc comment.
    pub fn help_line(&self) -> String {
        let mut s = self.help.to_string();
        if let Some(r) = self.range {
            s += &format!(" ({r})");
        }
        let default = if self.clap_default {
            None
        } else {
            self.default_help.or(self.default)
        };
        let bracket = match (self.applies, default) {
            ("", None) => None,
            ("", Some(d)) => Some(format!("default: {d}")),
            (a, None) => Some(a.to_string()),
            (a, Some(d)) => Some(format!("{a}; default: {d}")),
        };
        if let Some(b) = bracket {
            s += &format!(" [{b}]");
        }
        s
    }
}

/// Looks an option up by name.
///
/// # Panics
/// If no option has that name: the names are the program's own constants.
pub fn get(name: &str) -> &'static Opt {
    OPTIONS
        .iter()
        .find(|o| o.name == name)
        .unwrap_or_else(|| panic!("no option {name:?} in the option table"))
}

/// The help line of an option ([`Opt::help_line`]), for clap.
pub fn help(name: &str) -> String {
    get(name).help_line()
}

/// The default of an option clap applies, for clap.
///
/// # Panics
/// If the option has no default.
pub fn default(name: &str) -> &'static str {
    get(name)
        .default
        .unwrap_or_else(|| panic!("option {name:?} has no default"))
}

/// The option table, in the order of `pointsieve denoise --help`.
pub const OPTIONS: &[Opt] = &[
    Opt {
        name: "format",
        value: Some("las|laz|copc|ply|e57"),
        default: None,
        default_help: Some("each output keeps its input's file name and format"),
        clap_default: false,
        range: None,
        applies: "",
        help: "With -o DIR: write every output in this format, named after its input (tile.laz → DIR/tile.copc.laz)",
        fronts: FILES,
    },
    Opt {
        name: "method",
        value: Some("shift|sor|radius"),
        default: Some("shift"),
        default_help: None,
        clap_default: true,
        range: None,
        applies: "",
        help: "Detector: the shift score (judged by the adaptive rule unless --threshold paper), statistical (sor) or radius outlier removal",
        fronts: ALL,
    },
    Opt {
        name: "k",
        value: Some("N"),
        default: Some("10"),
        default_help: None,
        clap_default: false,
        range: Some("1..=1000"),
        applies: "shift, sor",
        help: "Neighbours per point",
        fronts: ALL,
    },
    Opt {
        name: "lambda",
        value: Some("L"),
        default: Some("0.5"),
        default_help: None,
        clap_default: false,
        range: Some("0 < λ < 1"),
        applies: "shift",
        help: "λ of the λ/μ smoother",
        fronts: ALL,
    },
    Opt {
        name: "mu",
        value: Some("M"),
        default: Some("-0.53"),
        default_help: None,
        clap_default: false,
        range: Some("-1 < μ < -λ"),
        applies: "shift",
        help: "μ of the λ/μ smoother",
        fronts: ALL,
    },
    Opt {
        name: "iterations",
        value: Some("N"),
        default: Some("10"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift",
        help: "Smoothing iterations N",
        fronts: ALL,
    },
    Opt {
        name: "sigma",
        value: Some("C"),
        default: Some("3 (adaptive), 2 (paper, sor)"),
        default_help: Some("3 for the adaptive shift rule, 2 for --threshold paper and sor"),
        clap_default: false,
        range: Some("> 0"),
        applies: "shift, sor",
        help: "Threshold coefficient c: remove scores above m + c·σ",
        fronts: ALL,
    },
    Opt {
        name: "threshold",
        value: Some("adaptive|paper"),
        default: Some("adaptive"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift",
        help: "How the shift method judges its scores: adaptive (cluster pass, then T = max(m + c·σ, a·ε)) or paper (the paper's rule, docs/method.md §1: T = m + c·σ)",
        fronts: ALL,
    },
    Opt {
        name: "eps-floor",
        value: Some("A"),
        default: Some("0.8"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift, adaptive",
        help: "The ε floor a of the adaptive rule: no shift below a·ε is judged noise",
        fronts: ALL,
    },
    Opt {
        name: "clusters",
        value: Some("on|off"),
        default: Some("on"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift, adaptive",
        help: "The cluster pass of the adaptive rule: small detached blobs of the mutual k-NN graph removed whole",
        fronts: ALL,
    },
    Opt {
        name: "passes",
        value: Some("P"),
        default: Some("3 (shift), 1 (sor, radius)"),
        default_help: Some("3 for shift; 1 for sor and radius, as PCL, Open3D and PDAL run them"),
        clap_default: false,
        range: None,
        applies: "",
        help: "Maximum passes; stops early when a pass removes nothing",
        fronts: ALL,
    },
    Opt {
        name: "shift",
        value: Some("normal|full"),
        default: Some("normal"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift",
        help: "Shift measure: along the PCA normal, or the full displacement",
        fronts: ALL,
    },
    Opt {
        name: "smoother",
        value: Some("taubin|laplacian"),
        default: Some("taubin"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "shift",
        help: "Low-pass smoother",
        fronts: ALL,
    },
    Opt {
        name: "radius",
        value: Some("R"),
        default: Some("1"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "radius",
        help: "Radius R",
        fronts: ALL,
    },
    Opt {
        name: "min-neighbours",
        value: Some("M"),
        default: Some("2"),
        default_help: None,
        clap_default: false,
        range: None,
        applies: "radius",
        help: "Minimum neighbours M within R",
        fronts: ALL,
    },
    Opt {
        name: "ignore-class",
        value: Some("LIST"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Classes that take no part, e.g. 2,7,18",
        fronts: FILES,
    },
    Opt {
        name: "scanner",
        value: Some("X,Y,Z|poses|off"),
        default: None,
        default_help: Some("E57 scan poses, default rule only"),
        clap_default: false,
        range: None,
        applies: "",
        help: "Scan position of LAS/LAZ/PLY inputs: removes mixed pixels first (docs/method.md §6); poses: E57 poses with any method; off: not even for E57",
        fronts: FILES,
    },
    Opt {
        name: "include-withheld",
        value: None,
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Let points flagged withheld take part",
        fronts: FILES,
    },
    Opt {
        name: "mode",
        value: Some("remove|classify|withheld|score|smooth"),
        default: Some("remove"),
        default_help: None,
        clap_default: true,
        range: None,
        applies: "",
        help: "Output mode",
        fronts: FILES,
    },
    Opt {
        name: "class",
        value: Some("N"),
        default: Some("7"),
        default_help: None,
        clap_default: true,
        range: None,
        applies: "",
        help: "Class for removed points in classify mode (7 low noise; 18 high noise needs formats 6-10)",
        fronts: FILES,
    },
    Opt {
        name: "truth-class",
        value: Some("LIST"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Classes that label true noise: prints precision, recall and F1 of the removed points",
        fronts: FILES,
    },
    Opt {
        name: "threads",
        value: Some("N"),
        default: Some("0"),
        default_help: None,
        clap_default: true,
        range: None,
        applies: "",
        help: "Worker threads (0: all cores)",
        fronts: ALL,
    },
    Opt {
        name: "memory",
        value: Some("SIZE"),
        default: Some("64MiB"),
        default_help: Some("64MiB; more is barely faster"),
        clap_default: false,
        range: None,
        applies: "",
        help: "Memory budget for the heap, e.g. 512MiB, 2GiB",
        fronts: ALL,
    },
    Opt {
        name: "chunk-points",
        value: Some("N"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Core points per chunk (overrides what --memory implies)",
        fronts: ALL,
    },
    Opt {
        name: "report",
        value: Some("FILE.json"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Write a JSON report",
        fronts: FILES,
    },
    Opt {
        name: "plot",
        value: Some("FILE.svg"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Draw the score histogram of each pass, with the fitted Gaussian and the threshold (SVG)",
        fronts: FILES,
    },
    Opt {
        name: "map",
        value: Some("FILE.png|FILE.svg"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Draw a map of what was removed: plan and side view, removed points coloured by pass (.png or .svg)",
        fronts: FILES,
    },
    Opt {
        name: "quiet",
        value: None,
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "No progress or summary on stderr",
        fronts: FILES,
    },
    Opt {
        name: "verbose",
        value: None,
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "One line on stderr as each step ends (read, bin, each sweep, the shift regions, each pass), with the seconds since the start: kept in logs, unlike the bars",
        fronts: FILES,
    },
    Opt {
        name: "allow-precision-loss",
        value: None,
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "PLY to LAS/LAZ: write even when the LAS grid rounds coordinates by more than the input's own precision",
        fronts: FILES,
    },
    Opt {
        name: "las-scale",
        value: Some("STEP"),
        default: None,
        default_help: Some(
            "the finest power of ten that fits the data, refused if it rounds by more than the input's own precision",
        ),
        clap_default: false,
        range: None,
        applies: "",
        help: "PLY or E57 to LAS/LAZ/COPC: the coordinate step (scale) of the LAS written, e.g. 0.001 for millimetres; its rounding is taken as asked (reported, not refused)",
        fronts: FILES,
    },
    Opt {
        name: "allow-mixed-crs",
        value: None,
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Merge inputs whose coordinate reference systems differ (no reprojection is done)",
        fronts: FILES,
    },
    Opt {
        name: "quantum",
        value: Some("Q"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "The coordinates' precision, which sets the floor of the adaptive rule's thresholds (the files' scale in a file run)",
        fronts: POINTS,
    },
    Opt {
        name: "scratch",
        value: Some("DIR"),
        default: None,
        default_help: None,
        clap_default: false,
        range: None,
        applies: "",
        help: "Folder for the run's scratch files",
        fronts: POINTS,
    },
];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{
        self, Config, Method, MethodName, MethodOptions, RadiusParams, ShiftParams, ShiftRule,
        SorParams, Threshold,
    };

    fn num(name: &str) -> f64 {
        default(name).parse().unwrap()
    }

    /// The defaults the table shows are the ones the code applies.
    #[test]
    fn defaults_are_the_codes() {
        let s = ShiftParams::default();
        assert_eq!(num("k"), s.k as f64);
        assert_eq!(num("k"), SorParams::default().k as f64);
        assert_eq!(num("lambda"), s.lambda);
        assert_eq!(num("mu"), s.mu);
        assert_eq!(num("iterations"), s.iterations as f64);
        assert_eq!(num("eps-floor"), ShiftRule::EPS_FLOOR);
        let r = RadiusParams::default();
        assert_eq!(num("radius"), r.radius);
        assert_eq!(num("min-neighbours"), r.min_neighbours as f64);
        assert_eq!(
            config::parse_size(default("memory")).unwrap(),
            config::DEFAULT_MEMORY
        );
        let c = Config::new(
            vec![],
            "o.las".into(),
            MethodOptions::default().params().unwrap(),
        );
        assert_eq!(num("class"), c.output.class as f64);
        assert_eq!(num("threads"), c.threads as f64);
        assert_eq!(default("mode"), c.output.mode.name());
        let adaptive = ShiftRule::Adaptive {
            eps_floor: ShiftRule::EPS_FLOOR,
            clusters: true,
        };
        assert_eq!(
            default("sigma"),
            format!(
                "{} (adaptive), {} (paper, sor)",
                adaptive.default_sigma(),
                ShiftRule::Paper.default_sigma()
            )
        );
        assert_eq!(SorParams::default().sigma, ShiftRule::Paper.default_sigma());
        let passes = |m| {
            MethodOptions {
                method: m,
                ..Default::default()
            }
            .params()
            .unwrap()
            .passes
        };
        assert_eq!(
            default("passes"),
            format!(
                "{} (shift), {} (sor, radius)",
                passes(MethodName::Shift),
                passes(MethodName::Sor)
            )
        );
        assert_eq!(passes(MethodName::Sor), passes(MethodName::Radius));
        let given = MethodOptions::default().params().unwrap();
        let Method::Shift(p) = given.method else {
            panic!("shift is the default method")
        };
        assert_eq!(default("method"), "shift");
        assert_eq!(p.rule, adaptive);
        assert_eq!(default("threshold"), "adaptive");
        assert_eq!(default("clusters"), "on");
        assert_eq!(default("shift"), "normal");
        assert_eq!(default("smoother"), "taubin");
        assert_eq!(p.shift, s.shift);
        assert_eq!(p.smoother, s.smoother);
        assert_eq!(format!("{:?}", s.shift).to_lowercase(), "normal");
        assert_eq!(format!("{:?}", s.smoother).to_lowercase(), "taubin");
    }

    /// An option is accepted by exactly the methods (and rules) the table says it
    /// applies to.
    #[test]
    fn applies_is_the_codes() {
        let set = |name: &str, m: MethodName, paper: bool| {
            let mut o = MethodOptions {
                method: m,
                ..Default::default()
            };
            if paper {
                o.threshold = Some(Threshold::Paper);
            }
            match name {
                "k" => o.k = Some(10),
                "lambda" => o.lambda = Some(0.5),
                "mu" => o.mu = Some(-0.53),
                "iterations" => o.iterations = Some(10),
                "sigma" => o.sigma = Some(2.0),
                "threshold" => o.threshold = Some(Threshold::Adaptive),
                "eps-floor" => o.eps_floor = Some(0.8),
                "clusters" => o.clusters = Some(true),
                "shift" => o.shift = Some(config::ShiftKind::Normal),
                "smoother" => o.smoother = Some(config::Smoother::Taubin),
                "radius" => o.radius = Some(1.0),
                "min-neighbours" => o.min_neighbours = Some(2),
                "passes" => o.passes = Some(1),
                _ => return None,
            }
            Some(o.params().is_ok())
        };
        let mut seen = 0;
        for o in OPTIONS {
            for (m, paper, words) in [
                (MethodName::Shift, false, ["shift", "adaptive"]),
                (MethodName::Shift, true, ["shift", "paper"]),
                (MethodName::Sor, false, ["sor", "sor"]),
                (MethodName::Radius, false, ["radius", "radius"]),
            ] {
                // `--threshold adaptive` with the paper's rule is a contradiction, not a
                // misplaced option.
                if paper && o.name == "threshold" {
                    continue;
                }
                let Some(ok) = set(o.name, m, paper) else {
                    continue;
                };
                seen += 1;
                let listed: Vec<&str> = o.applies.split(", ").collect();
                let expected = o.applies.is_empty()
                    || (listed.contains(&words[0])
                        && listed
                            .iter()
                            .all(|w| !["adaptive", "paper"].contains(w) || *w == words[1]));
                assert_eq!(ok, expected, "--{} with {m:?} (paper: {paper})", o.name);
            }
        }
        assert!(seen > 40, "{seen}");
    }

    #[test]
    fn names_and_help_lines() {
        for (i, o) in OPTIONS.iter().enumerate() {
            assert!(OPTIONS[..i].iter().all(|p| p.name != o.name), "{}", o.name);
            assert!(!o.help.ends_with('.'), "{}", o.name);
            assert!(!o.clap_default || o.default.is_some(), "{}", o.name);
        }
        assert_eq!(
            get("k").help_line(),
            "Neighbours per point (1..=1000) [shift, sor; default: 10]"
        );
        assert_eq!(get("lambda").keywords(), ["lambda_", "lambda"]);
        assert_eq!(get("eps-floor").keyword(), "eps_floor");
    }
}
