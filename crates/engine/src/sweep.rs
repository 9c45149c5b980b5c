//! A sweep: the chunks of a plan loaded (with their halo) and indexed on a loader
//! thread, one chunk ahead through a bounded channel, and handed to the caller in plan
//! order. At most three chunks exist at once: one computed, one waiting, one loading.

use crate::chunk::Chunk;
use crate::store::{CellBox, Store};
use pointsieve_core::Result;
use pointsieve_core::ids::PointState;
use pointsieve_core::neighbours::Index;
use pointsieve_core::run::{Cancel, Progress};

/// Loads the chunks of `plan` with `halo`, builds their indexes on a loader thread, and
/// runs `f` on each non-empty one with its index, in plan order. Returns the points
/// loaded. Stops with [`pointsieve_core::Error::Interrupted`] at the next chunk once
/// `cancel` is requested.
#[allow(clippy::too_many_arguments)]
pub fn for_each_chunk(
    store: &Store,
    state: &[PointState],
    plan: &[CellBox],
    halo: f64,
    pass_no: usize,
    cancel: &Cancel,
    progress: &dyn Progress,
    mut f: impl FnMut(&Chunk, &Index) -> Result<()>,
) -> Result<u64> {
    progress.stage(&format!("pass {pass_no}"), plan.len() as u64);
    let (tx, rx) = crossbeam_channel::bounded::<(Chunk, Option<Index>)>(1);
    std::thread::scope(|sc| -> Result<u64> {
        // The loader also builds each chunk's index (mostly serial work), so that it
        // overlaps the previous chunk's parallel queries instead of idling a core.
        sc.spawn(move || {
            for b in plan {
                let c = store.load(*b, halo, state);
                let idx = (!c.is_empty()).then(|| Index::build(&c));
                if tx.send((c, idx)).is_err() {
                    break;
                }
            }
        });
        // Moved in here so that it is dropped whenever this closure returns, early or
        // not: a loader blocked on the full channel then wakes up and ends. (Kept
        // outside, an error or Ctrl-C here left the scope waiting for it forever.)
        let rx = rx;
        let t = std::time::Instant::now();
        let mut loaded = 0u64;
        for (c, idx) in rx.iter() {
            cancel.check()?;
            progress.inc(1);
            let Some(idx) = idx else { continue };
            loaded += c.len() as u64;
            f(&c, &idx)?;
        }
        progress.log(&format!(
            "pass {pass_no}: k-NN sweep of {} chunks, {loaded} points loaded with halos ({:.1} s)",
            plan.len(),
            t.elapsed().as_secs_f64()
        ));
        Ok(loaded)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::Scratch;
    use crate::store::{ChunkLimit, Grid, plan_chunks};
    use pointsieve_core::Error;
    use pointsieve_core::run::NoProgress;

    /// 5,000 points on a 100 × 50 lattice with some relief, all alive.
    fn lattice() -> (Store, Vec<PointState>) {
        let n = 5000;
        let pts: Vec<[f64; 3]> = (0..n)
            .map(|i| {
                [
                    (i % 100) as f64,
                    (i / 100) as f64,
                    ((i * 7) % 13) as f64 * 0.1,
                ]
            })
            .collect();
        let state = vec![PointState::ALIVE; n];
        let store = Store::build(
            Grid::new([99.0, 49.0, 1.2], 400),
            n,
            |g| pts[g],
            &state,
            &Scratch::heap(),
        )
        .unwrap();
        (store, state)
    }

    /// Regression: an error (or Ctrl-C) in the first chunk of a sweep hung the run,
    /// because the loader thread stayed blocked on the full channel.
    #[test]
    fn a_failing_chunk_ends_the_sweep_instead_of_hanging() {
        let (store, state) = lattice();
        let plan = plan_chunks(&store, ChunkLimit::Core(200));
        assert!(plan.len() >= 10);
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut seen = 0;
            let cancel = Cancel::new();
            let r = for_each_chunk(
                &store,
                &state,
                &plan,
                1.0,
                1,
                &cancel,
                &NoProgress,
                |_, _| {
                    seen += 1;
                    Err(Error::Internal("stop".into()))
                },
            );
            let _ = tx.send((r.is_err(), seen));
        });
        let got = rx.recv_timeout(std::time::Duration::from_secs(20));
        assert_eq!(
            got.ok(),
            Some((true, 1)),
            "the sweep did not end after its error"
        );
    }

    /// A cancelled token stops a sweep before its first chunk is computed.
    #[test]
    fn a_cancelled_sweep_stops_at_the_next_chunk() {
        let (store, state) = lattice();
        let plan = plan_chunks(&store, ChunkLimit::Core(100));
        let cancel = Cancel::new();
        cancel.request();
        let mut seen = 0;
        let r = for_each_chunk(
            &store,
            &state,
            &plan,
            1.0,
            1,
            &cancel,
            &NoProgress,
            |_, _| {
                seen += 1;
                Ok(())
            },
        );
        assert!(matches!(r, Err(Error::Interrupted)) && seen == 0);
    }
}
