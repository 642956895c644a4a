//! The loader consumed from a thread of a one-thread global rayon pool (as `monoscene` runs its
//! commands on the pool, with `RAYON_NUM_THREADS=1`): the producer prepares its batches with
//! rayon too, so a consumer that blocked would leave them nowhere to run. A file of its own:
//! it sets the process's global pool.

use candle_core::Device;
use monoscene_data::loader::{Loader, LoaderConfig};
use monoscene_data::nyu::{NyuDataset, NyuOptions};
use monoscene_data::synthetic;
use std::time::Duration;

#[test]
fn a_consumer_on_a_one_thread_pool_gets_every_batch() {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build_global()
        .expect("the first global pool of this test binary");
    let dir = tempfile::tempdir().unwrap();
    synthetic::write_split(dir.path(), "train", 3, 3).unwrap();
    let ds = NyuDataset::open(dir.path(), "train", NyuOptions::eval()).unwrap();
    let loader = Loader::new(ds, LoaderConfig::eval(1), Device::Cpu).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let got = rayon::scope(|_| {
            assert!(rayon::current_thread_index().is_some());
            // Every batch of one epoch, and a second epoch dropped after its first batch.
            let n = loader.epoch(0).map(|b| b.unwrap().len()).sum::<usize>();
            let first = loader.epoch(1).next().map(|b| b.unwrap().len());
            (n, first)
        });
        tx.send(got).unwrap();
    });
    let got = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("the consumer on the pool still waits after 2 minutes: a deadlock");
    assert_eq!(got, (3, Some(1)));
}
