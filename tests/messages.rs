//! What a run tells its user: where each file went, what each stage measured (in the
//! coordinates' unit), and the rule that set each threshold, in the lines, the plot and
//! the map. Regression tests for the placeholders and wrong labels of earlier versions.

mod common;
use common::*;

/// Regression: no run said where its outputs, report, plot and map went.
#[test]
fn a_run_names_every_file_it_wrote() {
    let t = TempDir::new("msg-named");
    let input = synth(&t, "plane", 3000, 1);
    let (out, rep, plot, map) = (
        t.join("o.las"),
        t.join("r.json"),
        t.join("p.svg"),
        t.join("m.png"),
    );
    let args = [
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
        "--report",
        rep.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
    ];
    let e = stderr(&ok(&args));
    let kept = records(&out).1.len();
    assert!(
        e.contains(&format!("wrote {kept} points to {}", out.display())),
        "{e}"
    );
    for (what, p) in [("report", &rep), ("plot", &plot), ("map", &map)] {
        assert!(
            e.contains(&format!("wrote the {what} to {}", p.display())),
            "{e}"
        );
    }
    // Not with -q.
    let mut quiet = args.to_vec();
    quiet.push("-q");
    assert!(!stderr(&ok(&quiet)).contains("wrote"));
    // -o -: the user's name for it, not the staging file.
    let o = bin()
        .args([
            "denoise",
            input.to_str().unwrap(),
            "-o",
            "-",
            "--method",
            "sor",
        ])
        .output()
        .unwrap();
    assert!(o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("points to standard output") && !e.contains("pointsieve-stdout"),
        "{e}"
    );
}

/// Regression: the cluster pass printed `m 0.00000, sigma 0.00000, T 0.00000`, the plane
/// rounds `eps 0.0000 … T 6.00000`, and the summary counted "7 passes" for `--passes 3`.
#[test]
fn stage_lines_say_what_each_stage_measured() {
    let t = TempDir::new("msg-stages");
    let out = t.join("o.las");
    let e = stderr(&ok(&[
        "denoise",
        data("autzen_trim.laz").to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]));
    let lines: Vec<&str> = e.lines().filter(|l| l.starts_with("pass ")).collect();
    let clusters = lines
        .iter()
        .find(|l| l.contains("(clusters)"))
        .expect("a cluster pass");
    assert!(
        !clusters.contains("sigma") && !clusters.contains("T 0"),
        "{clusters}"
    );
    let plane = lines
        .iter()
        .find(|l| l.contains("(plane)"))
        .expect("a plane round");
    assert!(
        !plane.contains("ε") && plane.contains("T 6 (fixed ratio)"),
        "{plane}"
    );
    // autzen's CRS is in feet; its first shift pass is cut at the ε floor.
    let shift = lines
        .iter()
        .find(|l| l.contains("(shift)"))
        .expect("a shift pass");
    assert!(
        shift.contains(" ft") && shift.contains("the ε floor a·ε"),
        "{shift}"
    );
    assert!(e.contains(&format!("in {} stages", lines.len())), "{e}");
}

/// Regression: the map's scale bar said "200 m" for autzen, whose CRS is in feet, and the
/// plot's legend said "T = m + cσ" for a threshold set by the ε floor.
#[test]
fn map_and_plot_label_units_and_rules() {
    let t = TempDir::new("msg-units");
    let (map, plot, rep) = (t.join("m.svg"), t.join("p.svg"), t.join("r.json"));
    let autzen = data("autzen_trim.laz");
    ok(&[
        "denoise",
        autzen.to_str().unwrap(),
        "-o",
        t.join("o.las").to_str().unwrap(),
        "--map",
        map.to_str().unwrap(),
        "--plot",
        plot.to_str().unwrap(),
        "--report",
        rep.to_str().unwrap(),
    ]);
    let svg = std::fs::read_to_string(&map).unwrap();
    assert!(
        svg.contains("scale in feet") && svg.contains(" ft<"),
        "no feet in the map"
    );
    assert!(
        !svg.contains(" m<") && !svg.contains(" cm<"),
        "metres in the map"
    );
    let plot = std::fs::read_to_string(&plot).unwrap();
    assert!(plot.contains("the ε floor a·ε"), "plot legend");
    let r = std::fs::read_to_string(&rep).unwrap();
    assert!(r.contains(r#""coordinate_unit": "foot""#), "{r}");
    // No CRS: coordinate units.
    let input = synth(&t, "plane", 3000, 2);
    let map2 = t.join("m2.svg");
    ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        t.join("o2.las").to_str().unwrap(),
        "--method",
        "sor",
        "--map",
        map2.to_str().unwrap(),
    ]);
    let svg = std::fs::read_to_string(&map2).unwrap();
    assert!(
        svg.contains("coordinate units"),
        "no 'coordinate units' in the map"
    );
}

/// Regression: converting a LAS with a CRS to PLY dropped the CRS without a word.
#[test]
fn converting_to_ply_says_the_crs_is_not_kept() {
    let t = TempDir::new("msg-ply-crs");
    let out = t.join("o.ply");
    let autzen = data("autzen_trim.laz");
    let args = [
        "denoise",
        autzen.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
    ];
    let e = stderr(&ok(&args));
    assert!(e.contains("PLY has no coordinate reference system"), "{e}");
    // A cloud without a CRS has nothing to lose.
    let input = synth(&t, "plane", 2000, 3);
    let out2 = t.join("o2.ply");
    let e = stderr(&ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out2.to_str().unwrap(),
        "--method",
        "sor",
    ]));
    assert!(!e.contains("coordinate reference system"), "{e}");
}

/// Regression: `--method sor` on identical points gave no warning (the shift method does).
#[test]
fn sor_on_identical_points_warns() {
    let t = TempDir::new("msg-sor-identical");
    let input = t.join("same.las");
    write_las(&input, &vec![[3.0, 4.0, 5.0]; 2000], None, None);
    let out = t.join("o.las");
    let e = stderr(&ok(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
        "--method",
        "sor",
    ]));
    assert!(
        e.contains("warning") && e.contains("nothing could be judged"),
        "{e}"
    );
    assert_eq!(records(&out).1.len(), 2000);
}

/// Regression: `--las-scale 1e300` was echoed as 302 digits.
#[test]
fn a_huge_las_scale_is_echoed_short() {
    let t = TempDir::new("msg-las-scale");
    let input = synth(&t, "plane", 500, 1);
    let o = run(&[
        "denoise",
        input.to_str().unwrap(),
        "-o",
        t.join("o.las").to_str().unwrap(),
        "--las-scale",
        "1e300",
    ]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(e.contains("--las-scale 1e300:") && e.len() < 300, "{e}");
}
