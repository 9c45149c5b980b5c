//! Read throughput of the E57 reader (`pointsieve-io`'s, on the `e57` crate): opening
//! (every record decoded once to count the valid points) and one streamed read of the
//! records, each timed; prints `points open_s stream_s`. Used by benches/e57_read.sh
//! against pye57 (libE57Format).
//!
//!     cargo run --release --example e57_read -- FILE.e57

use pointsieve::io::e57::{E57Input, RECORD_LEN};
use std::time::Instant;

fn main() {
    let path = std::env::args().nth(1).expect("usage: e57_read FILE.e57");
    let t = Instant::now();
    let e = E57Input::open(std::path::Path::new(&path)).expect("open");
    let open_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mut n = 0u64;
    let mut sum = 0.0f64;
    e.for_each_block(
        |_, b| {
            for r in b.chunks_exact(RECORD_LEN) {
                sum += f64::from_le_bytes(r[..8].try_into().unwrap());
                n += 1;
            }
            Ok::<(), String>(())
        },
        |m| m,
    )
    .expect("read");
    let stream_s = t.elapsed().as_secs_f64();
    assert_eq!(n, e.count);
    println!("{n} {open_s:.3} {stream_s:.3} (x sum {sum:.3e})");
}
