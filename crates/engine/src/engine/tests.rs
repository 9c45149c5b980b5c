use super::*;
use pointsieve_core::params::{Method, ShiftParams, SorParams};
use pointsieve_core::run::{NoProgress, Progress};

/// A wavy surface with a few points far above it.
fn cloud(n: usize) -> Vec<[f64; 3]> {
    let mut r = crate::test_rng(99);
    (0..n)
        .map(|i| {
            let (x, y) = (r() * 40.0, r() * 40.0);
            let z = (x * 0.3).sin() + 0.02 * r() + if i % 97 == 0 { 3.0 * r() + 1.0 } else { 0.0 };
            [x, y, z]
        })
        .collect()
}

/// Runs `params` over `pts` with ids kept narrow or wide: (states, scores by slot).
fn run(params: &Params, pts: &[[f64; 3]], wide: bool) -> (Vec<u8>, Vec<u64>) {
    let (r, out) = run_with(params, pts, wide, &Cancel::new(), &NoProgress);
    r.unwrap();
    out
}

/// [`run`] with a cancel token and progress: the run's result beside what it left.
fn run_with(
    params: &Params,
    pts: &[[f64; 3]],
    wide: bool,
    cancel: &Cancel,
    progress: &dyn Progress,
) -> (Result<PassesSummary>, (Vec<u8>, Vec<u64>)) {
    let scratch = Scratch::heap();
    let mut state = scratch.alloc::<PointState>(pts.len(), "state").unwrap();
    state.as_mut_slice()[3] = PointState::IGNORED;
    let grid = crate::store::Grid::new([40.0, 40.0, 5.0], pts.len() / 16);
    let store = Store::build_with(
        grid,
        pts.len(),
        |g| pts[g],
        state.as_slice(),
        &scratch,
        wide,
        700,
    )
    .unwrap();
    let opts = EngineOptions {
        memory: 64 << 20,
        chunk_points: Some(400),
        quantum: 1e-3,
        diagonal: 60.0,
        smooth_only: false,
    };
    let mut e = Engine::new(params, store, state, opts, &scratch).unwrap();
    let r = e.run(cancel, progress);
    let states = e.state().iter().map(|s| s.byte()).collect();
    let scores = e.scores_by_slot().iter().map(|v| v.to_bits()).collect();
    (r, (states, scores))
}

/// Regression: a 300M-point default run kept computing for more than 15 s after
/// SIGTERM, in the cluster pass (its whole-cloud union-find and judging had no cancel
/// check). A cancel requested during the last chunk of the graph's sweep now stops the
/// run before any later sweep begins.
#[test]
fn a_cancel_after_the_graph_sweep_stops_in_the_cluster_pass() {
    use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering::SeqCst};
    /// Requests the cancel when the first sweep (a stage with chunks) has had its
    /// last chunk; counts the stages begun after that.
    struct CancelAtFirstSweepEnd<'a> {
        cancel: &'a Cancel,
        total: AtomicU64,
        done: AtomicU64,
        sweeps: AtomicUsize,
        stages_after: AtomicUsize,
    }
    impl Progress for CancelAtFirstSweepEnd<'_> {
        fn stage(&self, _: &str, total: u64) {
            if self.cancel.is_requested() {
                self.stages_after.fetch_add(1, SeqCst);
            }
            if total > 0 {
                self.sweeps.fetch_add(1, SeqCst);
            }
            self.total.store(total, SeqCst);
            self.done.store(0, SeqCst);
        }
        fn inc(&self, n: u64) {
            let done = self.done.fetch_add(n, SeqCst) + n;
            if self.sweeps.load(SeqCst) == 1 && done == self.total.load(SeqCst) {
                self.cancel.request();
            }
        }
        fn finish(&self) {}
    }
    let cancel = Cancel::new();
    let p = CancelAtFirstSweepEnd {
        cancel: &cancel,
        total: AtomicU64::new(0),
        done: AtomicU64::new(0),
        sweeps: AtomicUsize::new(0),
        stages_after: AtomicUsize::new(0),
    };
    let params = Params {
        method: Method::Shift(ShiftParams::default()),
        passes: 3,
    };
    let (r, _) = run_with(&params, &cloud(3000), false, &cancel, &p);
    assert!(cancel.is_requested(), "the first sweep never ended");
    assert!(matches!(r, Err(Error::Interrupted)), "{r:?}");
    assert_eq!(
        p.stages_after.load(SeqCst),
        0,
        "a stage began after the cancel"
    );
}

/// Ids kept as u64 (a run beyond 4G points) give the bytes of u32 ids, for SOR and
/// both rules of the shift method.
#[test]
fn wide_ids_give_the_same_result() {
    let pts = cloud(3000);
    let methods = [
        Method::Sor(SorParams::default()),
        Method::Shift(ShiftParams::paper()),
        Method::Shift(ShiftParams::default()),
    ];
    for method in methods {
        let params = Params { method, passes: 3 };
        let narrow = run(&params, &pts, false);
        let wide = run(&params, &pts, true);
        let removed = narrow.0.iter().filter(|&&s| s != 0 && s != 255).count();
        assert!(removed > 0, "{params:?}: nothing removed");
        assert!(narrow == wide, "{params:?}: narrow and wide ids differ");
    }
}

/// `near_bits` says whether a marked point lies within a reach, as a brute-force
/// scan does (a conservative yes only when the reach spans too many cells).
#[test]
fn near_bits_finds_exactly_the_marked_points_within_reach() {
    let pts = cloud(3000);
    let state = vec![PointState::ALIVE; pts.len()];
    let store = Store::build(
        crate::store::Grid::new([40.0, 40.0, 5.0], 300),
        pts.len(),
        |g| pts[g],
        &state,
        &Scratch::heap(),
    )
    .unwrap();
    let n = store.len();
    let axes = store.axes();
    let at = |s: usize| [axes[0][s], axes[1][s], axes[2][s]];
    let mut bits = vec![0u64; n.div_ceil(64)];
    for s in (0..n).filter(|s| s % 37 == 5) {
        bits[s / 64] |= 1 << (s % 64);
    }
    let mut r = crate::test_rng(7);
    let (mut yes, mut no) = (0, 0);
    for s in (0..n).step_by(7) {
        let d = r() * 2.5;
        let want = (0..n).any(|t| is_set(&bits, t) && dist2(at(s), at(t)) <= d * d * (1.0 + 1e-9));
        assert_eq!(
            near_bits(&store, &bits, at(s), d),
            want,
            "slot {s}, reach {d}"
        );
        if want { yes += 1 } else { no += 1 }
    }
    assert!(yes > 20 && no > 20, "{yes} near, {no} not");
    // A marked point exactly at the reach counts; an infinite reach is a yes.
    let t = (0..n).find(|&t| is_set(&bits, t)).unwrap();
    let s = (t + 1..n).find(|&s| !is_set(&bits, s)).unwrap();
    let d = dist2(at(s), at(t)).sqrt();
    assert!(near_bits(&store, &bits, at(s), d));
    assert!(near_bits(
        &store,
        &vec![0; bits.len()],
        at(s),
        f64::INFINITY
    ));
}

/// An engine over `pts` whose points start in `init` (empty: every point alive).
fn engine_on(params: &Params, pts: &[[f64; 3]], init: &[PointState]) -> Engine {
    let scratch = Scratch::heap();
    let mut state = scratch.alloc::<PointState>(pts.len(), "state").unwrap();
    if !init.is_empty() {
        state.as_mut_slice().copy_from_slice(init);
    }
    let grid = crate::store::Grid::new([40.0, 40.0, 5.0], pts.len() / 16);
    let store = Store::build_with(
        grid,
        pts.len(),
        |g| pts[g],
        state.as_slice(),
        &scratch,
        false,
        700,
    )
    .unwrap();
    let opts = EngineOptions {
        memory: 64 << 20,
        chunk_points: Some(400),
        quantum: 1e-3,
        diagonal: 60.0,
        smooth_only: false,
    };
    Engine::new(params, store, state, opts, &scratch).unwrap()
}

/// A following shard step keeps its engine and takes the merged states after a pass
/// (`set_states`: its halo's points are judged by their owners, so a point its own rule
/// removed may live and one it kept may be gone). Its next pass must equal a new
/// engine's on those states (the step's fallback, and what the one-machine run
/// computes): the same states and the same scores, bit for bit, for both rules of the
/// shift method (stale lists, the plane rounds' skip and the first sweep's summaries
/// are only reused where no neighbour changed).
#[test]
fn a_pass_after_set_states_equals_a_new_engine_on_those_states() {
    let pts = cloud(3000);
    let (cancel, mut sum) = (Cancel::new(), PassesSummary::default());
    for method in [
        Method::Shift(ShiftParams::paper()),
        Method::Shift(ShiftParams::default()),
    ] {
        let params = Params { method, passes: 3 };
        let mut kept = engine_on(&params, &pts, &[]);
        let mut ends = Vec::new();
        let (mut pr, _) = kept
            .run_pass(1, &mut Local, &cancel, &NoProgress, &mut sum)
            .unwrap();
        let mut compared = 0;
        for pass in 1..=6 {
            // The owners' decisions: the first point removed here lives, and one
            // that lived goes.
            let mut s = kept.state().to_vec();
            if let Some(i) = s.iter().position(|x| x.removed_pass() == Some(pass as u8)) {
                s[i] = PointState::ALIVE;
            }
            let j = (0..s.len())
                .find(|&i| s[i].is_alive() && i % 11 == pass)
                .unwrap();
            s[j] = PointState::removed_in(pass as u8);
            kept.set_states(|i| s[i]);
            assert!(kept.state() == &s[..], "set_states did not set the states");
            let removed = s
                .iter()
                .filter(|x| x.removed_pass() == Some(pass as u8))
                .count() as u64;
            ends.push((removed, pr.eps));
            if !kept.detector_mut().replay(removed, pr.eps) {
                break;
            }
            let mut fresh = engine_on(&params, &pts, &s);
            for &(r, e) in &ends {
                assert!(fresh.detector_mut().replay(r, e));
            }
            let next = pass + 1;
            let a = kept
                .run_pass(next, &mut Local, &cancel, &NoProgress, &mut sum)
                .unwrap();
            let b = fresh
                .run_pass(next, &mut Local, &cancel, &NoProgress, &mut sum)
                .unwrap();
            assert_eq!(a.1, b.1, "{params:?} pass {next}: ends differ");
            assert!(
                kept.state() == fresh.state(),
                "{params:?} pass {next}: states differ"
            );
            let alive = |e: &Engine| -> Vec<u64> {
                let sc = e.scores_by_slot();
                (0..sc.len())
                    .filter(|&i| s[e.store.ids().get(i).index()].is_alive())
                    .map(|i| sc[i].to_bits())
                    .collect()
            };
            assert!(
                alive(&kept) == alive(&fresh),
                "{params:?} pass {next}: scores differ"
            );
            compared += 1;
            pr = a.0;
        }
        assert!(compared >= 2, "{params:?}: only {compared} passes compared");
    }
}
