//! Recall and precision of the mixed-pixel test (`core::beam`) on simulated terrestrial
//! scans (`benches/scan_sim.rs`): random scenes of few, some and many boxes (edge
//! density), two stations each, every station's scan judged from its own position; and
//! the same scenes scanned with a one-ray footprint (no mixed pixels) for the fraction
//! a clean scan loses. Prints markdown tables by edge density and by range.
//!
//!     cargo run --release --example mixed_pixels -- SEEDS [WINDOW TOL_ABS TOL_REL [MAX_SAME [ROUNDS]]]
//!
//! SEEDS is a range `a..b`; tune on some seeds, report on others (BENCHMARKS.md).

#[path = "scan_sim.rs"]
mod scan_sim;

use pointsieve::core::beam::{BeamIndex, BeamParams, Work, angular_step, judge, mixed_pixels};
use scan_sim::{Rng, Sim, Truth, scan, scene};

/// Counts for one cell of a table.
#[derive(Default, Clone, Copy)]
struct Tally {
    tp: u64,
    fp: u64,
    fn_: u64,
    blend_flagged: u64,
    blend: u64,
    points: u64,
}

impl Tally {
    fn add(&mut self, t: Truth, flagged: bool) {
        self.points += 1;
        match (t, flagged) {
            (Truth::Mixed, true) => self.tp += 1,
            (Truth::Mixed, false) => self.fn_ += 1,
            (Truth::Surface, true) => self.fp += 1,
            (Truth::Blend, f) => {
                self.blend += 1;
                self.blend_flagged += f as u64;
            }
            _ => {}
        }
    }
    fn merge(&mut self, o: &Tally) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.points += o.points;
        self.blend += o.blend;
        self.blend_flagged += o.blend_flagged;
    }
    fn row(&self, label: &str) -> String {
        let mixed = self.tp + self.fn_;
        let rec = self.tp as f64 / mixed.max(1) as f64;
        let prec = self.tp as f64 / (self.tp + self.fp).max(1) as f64;
        format!(
            "| {label} | {} | {mixed} ({:.2} %) | {} | {rec:.3} | {prec:.3} | {} of {} |",
            self.points,
            100.0 * mixed as f64 / self.points.max(1) as f64,
            self.tp + self.fp,
            self.blend_flagged,
            self.blend
        )
    }
}

fn range_bin(station: [f64; 3], p: [f64; 3]) -> usize {
    let r =
        ((p[0] - station[0]).powi(2) + (p[1] - station[1]).powi(2) + (p[2] - station[2]).powi(2))
            .sqrt();
    [10.0, 25.0, 50.0].iter().filter(|&&b| r >= b).count()
}

const RANGES: [&str; 4] = ["< 10 m", "10–25 m", "25–50 m", "≥ 50 m"];
const DENSITY: [(&str, usize); 3] = [
    ("few edges (10 boxes)", 10),
    ("some (40)", 40),
    ("many (150)", 150),
];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (a, b) = args[0].split_once("..").expect("SEEDS as a..b");
    let seeds: Vec<u64> = (a.parse().unwrap()..b.parse().unwrap()).collect();
    let mut p = BeamParams::default();
    if args.len() >= 4 {
        p = BeamParams {
            window_steps: args[1].parse().unwrap(),
            tol_abs: args[2].parse().unwrap(),
            tol_rel: args[3].parse().unwrap(),
            max_same: args.get(4).map_or(2, |v| v.parse().unwrap()),
            rounds: args.get(5).map_or(4, |v| v.parse().unwrap()),
        };
    }
    p.validate().unwrap();
    let sim = Sim::default();
    let clean_sim = Sim { sub: 1, ..sim };
    let mut by_density = [Tally::default(); 3];
    let mut by_range = [Tally::default(); 4];
    let mut by_off = [Tally::default(); 3];
    let mut clean = [(0u64, 0u64); 3];
    let mut steps = Vec::new();
    for &seed in &seeds {
        for (di, &(_, n)) in DENSITY.iter().enumerate() {
            let mut rng = Rng::new(seed * 1000 + di as u64);
            let st = [
                [0.0, 0.0, sim.height],
                [
                    rng.uniform(-25.0, 25.0),
                    rng.uniform(-25.0, 25.0),
                    sim.height,
                ],
            ];
            let sc = scene(&mut rng, n, &st);
            for &s in &st {
                for (cfg, is_clean) in [(&sim, false), (&clean_sim, true)] {
                    let (pts, truth, off) = scan(&sc, s, cfg, &mut rng);
                    let step = angular_step(s, &pts, 0.05).expect("a step");
                    steps.push(step);
                    let f = mixed_pixels(s, &pts, step, &p);
                    if std::env::var_os("BEAM_DEBUG").is_some() {
                        debug(s, &pts, &truth, &off, &f, step, &p, is_clean);
                    }
                    if is_clean {
                        clean[di].0 += f.iter().filter(|&&x| x).count() as u64;
                        clean[di].1 += pts.len() as u64;
                        continue;
                    }
                    for i in 0..pts.len() {
                        by_density[di].add(truth[i], f[i]);
                        by_range[range_bin(s, pts[i])].add(truth[i], f[i]);
                        let ob = [0.1, 0.3].iter().filter(|&&b| off[i] >= b).count();
                        by_off[ob].add(truth[i], f[i]);
                    }
                }
            }
        }
    }
    steps.sort_by(f64::total_cmp);
    println!(
        "seeds {a}..{b}, params {p:?}, true step {}, estimated step median {:.5}\n",
        sim.step,
        steps[steps.len() / 2]
    );
    let head = "| | returns | mixed pixels | flagged | recall | precision | blends flagged |\n|---|---|---|---|---|---|---|";
    println!("{head}");
    let mut all = Tally::default();
    for (di, t) in by_density.iter().enumerate() {
        println!("{}", t.row(DENSITY[di].0));
        all.merge(t);
    }
    println!("{}", all.row("all"));
    println!("\n{head}");
    for (ri, t) in by_range.iter().enumerate() {
        println!("{}", t.row(RANGES[ri]));
    }
    println!(
        "\n| off the nearest surface | returns | mixed pixels | flagged | recall | precision | blends flagged |\n|---|---|---|---|---|---|---|"
    );
    for (oi, t) in by_off.iter().enumerate() {
        println!(
            "{}",
            t.row(["< 0.1 m (all surface points)", "0.1–0.3 m", "≥ 0.3 m"][oi])
        );
    }
    println!(
        "\n| clean scans (one-ray footprint) | returns | flagged | fraction |\n|---|---|---|---|"
    );
    for (di, &(f, n)) in clean.iter().enumerate() {
        println!(
            "| {} | {n} | {f} | {:.3} % |",
            DENSITY[di].0,
            100.0 * f as f64 / n.max(1) as f64
        );
    }
}

/// Prints the first false positives and misses of a scan with what the test saw.
#[allow(clippy::too_many_arguments)]
fn debug(
    s: [f64; 3],
    pts: &[[f64; 3]],
    truth: &[Truth],
    off: &[f64],
    f: &[bool],
    step: f64,
    p: &BeamParams,
    clean: bool,
) {
    let w = step * p.window_steps;
    let idx = BeamIndex::build(s, pts, w);
    let mut wk = Work::default();
    let (mut nfp, mut nfn) = (0, 0);
    for i in 0..pts.len() {
        let fp = f[i] && truth[i] == Truth::Surface;
        let fnn = !f[i] && truth[i] == Truth::Mixed && off[i] > 0.3;
        if (fp && nfp < 15) || (fnn && nfn < 15 && !clean) {
            let v = [0, 1, 2].map(|a| pts[i][a] - s[a]);
            let r = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            let j = judge(&idx, pts, i, w, p, None, &mut wk);
            println!(
                "{} {} r {r:.2} el {:.3} p {:?} {j:?}",
                if fp { "FP" } else { "FN" },
                if clean { "clean" } else { "" },
                (v[2] / r).asin(),
                pts[i].map(|c| (c * 100.0).round() / 100.0)
            );
            if fp { nfp += 1 } else { nfn += 1 }
        }
    }
}
