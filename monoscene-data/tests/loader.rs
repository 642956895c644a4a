//! The batching loader and the preprocess cache on synthetic NYUv2 data.

use candle_core::Device;
use monoscene_data::cache;
use monoscene_data::loader::{Loader, LoaderConfig, SampleSource};
use monoscene_data::nyu::{NyuDataset, NyuOptions, NyuScan};
use monoscene_data::rng::Rng;
use monoscene_data::synthetic;

fn dataset(n: usize) -> (tempfile::TempDir, NyuDataset) {
    let dir = tempfile::tempdir().unwrap();
    synthetic::write_split(dir.path(), "train", n, 3).unwrap();
    let ds = NyuDataset::open(dir.path(), "train", NyuOptions::eval()).unwrap();
    (dir, ds)
}

#[test]
fn eval_batches_cover_every_sample_in_order() {
    let (_dir, ds) = dataset(5);
    let expected: Vec<_> = (0..5)
        .map(|i| ds.sample(i, &mut Rng::new(0)).unwrap())
        .collect();
    let loader = Loader::new(ds, LoaderConfig::eval(2), Device::Cpu).unwrap();
    assert_eq!(loader.len(), 3);
    let batches: Vec<_> = loader.epoch(0).map(|b| b.unwrap()).collect();
    assert_eq!(
        batches.iter().map(|b| b.len()).collect::<Vec<_>>(),
        vec![2, 2, 1]
    );
    let names: Vec<String> = batches.iter().flat_map(|b| b.names.clone()).collect();
    assert_eq!(
        names,
        expected.iter().map(|s| s.name.clone()).collect::<Vec<_>>()
    );
    // The batch holds exactly the samples' arrays.
    let b0 = &batches[0];
    let t: Vec<u8> = b0
        .target
        .as_ref()
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let want: Vec<u8> = expected[0]
        .target
        .as_ref()
        .unwrap()
        .as_slice()
        .iter()
        .chain(expected[1].target.as_ref().unwrap().as_slice())
        .copied()
        .collect();
    assert_eq!(t, want);
    let img: Vec<f32> = b0.img.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(&img[..expected[0].image.len()], &expected[0].image[..]);
}

#[test]
fn training_order_is_shuffled_per_epoch_and_reproducible() {
    let (_dir, ds) = dataset(6);
    let mut cfg = LoaderConfig::train(4, 9);
    cfg.prefetch = 1;
    let loader = Loader::new(ds, cfg.clone(), Device::Cpu).unwrap();
    // drop_last: 6 samples in batches of 4 -> one batch.
    assert_eq!(loader.len(), 1);
    let e0 = loader.batches(0);
    let e1 = loader.batches(1);
    assert_ne!(e0, e1);
    assert_eq!(e0, loader.batches(0));
    let all: Vec<Vec<usize>> = (0..20).map(|e| loader.batches(e)[0].clone()).collect();
    assert!(
        all.iter().any(|b| b.contains(&5)),
        "every sample is drawn some epoch"
    );
    // Augmentation streams are reproducible: the same epoch gives the same batch.
    let mut opts = NyuOptions::train();
    opts.fliplr = 0.5;
    let (_dir2, mut ds2) = dataset(4);
    ds2.options = opts;
    let loader = Loader::new(ds2, LoaderConfig::train(2, 1), Device::Cpu).unwrap();
    let a: Vec<_> = loader.epoch(3).map(|b| b.unwrap()).collect();
    let b: Vec<_> = loader.epoch(3).map(|b| b.unwrap()).collect();
    for (x, y) in a.iter().zip(&b) {
        let xi: Vec<f32> = x.img.flatten_all().unwrap().to_vec1().unwrap();
        let yi: Vec<f32> = y.img.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(xi, yi);
    }
}

#[test]
fn dropping_an_epoch_early_stops_the_producer() {
    let (_dir, ds) = dataset(4);
    let loader = Loader::new(ds, LoaderConfig::eval(1), Device::Cpu).unwrap();
    let mut epoch = loader.epoch(0);
    assert!(epoch.next().unwrap().is_ok());
    drop(epoch); // must not hang
    assert_eq!(loader.epoch(1).count(), 4);
}

#[test]
fn a_broken_sample_surfaces_as_an_error_naming_the_file() {
    let (dir, ds) = dataset(3);
    let jpg = ds.scans[1].2.clone();
    std::fs::remove_file(&jpg).unwrap();
    let loader = Loader::new(ds, LoaderConfig::eval(1), Device::Cpu).unwrap();
    let results: Vec<_> = loader.epoch(0).collect();
    assert!(results[0].is_ok());
    let err = results[1].as_ref().unwrap_err().to_string();
    assert!(err.contains(&jpg.display().to_string()), "{err}");
    drop(dir);
}

#[test]
fn cache_round_trips_and_is_used() {
    let (dir, ds) = dataset(2);
    let cache_dir = dir.path().join("cache");
    let ds = ds.with_cache(&cache_dir);
    let direct = NyuScan::read(&ds.scans[0].1).unwrap().targets();
    let first = ds.targets(0).unwrap();
    assert_eq!(first, direct);
    let path = cache::nyu_cache_path(&cache_dir, &ds.split, &ds.scans[0].0);
    assert!(path.exists());
    // Reading again comes from the cache: it still works without the .bin.
    std::fs::remove_file(&ds.scans[0].1).unwrap();
    assert_eq!(ds.targets(0).unwrap(), direct);
    assert_eq!(SampleSource::len(&ds), 2);
    // KITTI targets round-trip too.
    let t = monoscene_data::kitti::KittiTargets::from_1_1(
        monoscene_data::Grid::from_vec(
            [256, 256, 32],
            // Every class and the unknown label 255.
            (0..256 * 256 * 32)
                .map(|i| match i % 21 {
                    20 => 255,
                    c => c as u8,
                })
                .collect(),
        )
        .unwrap(),
    );
    let p = cache::kitti_cache_path(&cache_dir, "00", "000001");
    t.write_cache(&p).unwrap();
    assert_eq!(
        monoscene_data::kitti::KittiTargets::read_cache(&p).unwrap(),
        t
    );
}

/// Splits that hold scans of the same name (the synthetic splits do) keep apart in one cache,
/// and a cache file older than its scan is rebuilt from the scan.
#[test]
fn cache_keeps_splits_apart_and_follows_changed_scans() {
    let dir = tempfile::tempdir().unwrap();
    synthetic::write_split(dir.path(), "train", 1, 3).unwrap();
    synthetic::write_split(dir.path(), "test", 1, 4).unwrap();
    let cache = dir.path().join("cache");
    let open = |split: &str| {
        NyuDataset::open(dir.path(), split, NyuOptions::eval())
            .unwrap()
            .with_cache(&cache)
    };
    let direct = |ds: &NyuDataset| NyuScan::read(&ds.scans[0].1).unwrap().targets();
    let (train, test) = (open("train"), open("test"));
    assert_eq!(train.scans[0].0, test.scans[0].0, "same scene name");
    assert_ne!(direct(&train), direct(&test));
    assert_eq!(train.targets(0).unwrap(), direct(&train));
    assert_eq!(test.targets(0).unwrap(), direct(&test));
    assert_eq!(train.targets(0).unwrap(), direct(&train), "from the cache");
    // The train scan is replaced by another room; its cache file predates it.
    synthetic::write_split(dir.path(), "train", 1, 5).unwrap();
    let path = cache::nyu_cache_path(&cache, "train", &train.scans[0].0);
    std::fs::File::options()
        .write(true)
        .open(&path)
        .unwrap()
        .set_modified(std::time::UNIX_EPOCH + std::time::Duration::from_secs(1))
        .unwrap();
    let train = open("train");
    assert_eq!(train.targets(0).unwrap(), direct(&train));
    assert_ne!(direct(&train), direct(&test));
}

/// Data-parallel shares: the one seeded order's batches cut into equal parts, rank by rank,
/// whose union is the single process's batch; a batch that ranks cannot share equally, or a
/// loader that keeps a last incomplete batch, is refused.
#[test]
fn ranks_take_equal_shares_of_the_same_batches() {
    let (_dir, ds) = dataset(8);
    let ds = std::sync::Arc::new(ds);
    let one = Loader::from_arc(ds.clone(), LoaderConfig::train(4, 3), Device::Cpu).unwrap();
    let share = |rank| {
        let cfg = LoaderConfig {
            share: (rank, 2),
            ..LoaderConfig::train(4, 3)
        };
        Loader::from_arc(ds.clone(), cfg, Device::Cpu).unwrap()
    };
    let (a, b) = (share(0), share(1));
    for epoch in 0..3 {
        let whole = one.batches(epoch);
        let (x, y) = (a.batches(epoch), b.batches(epoch));
        assert_eq!((x.len(), y.len()), (whole.len(), whole.len()));
        for ((w, x), y) in whole.iter().zip(&x).zip(&y) {
            assert_eq!((x.len(), y.len()), (2, 2));
            assert_eq!(&[x.as_slice(), y.as_slice()].concat(), w);
        }
    }
    for cfg in [
        LoaderConfig {
            share: (0, 3),
            ..LoaderConfig::train(4, 3)
        },
        LoaderConfig {
            share: (2, 2),
            ..LoaderConfig::train(4, 3)
        },
        LoaderConfig {
            share: (0, 2),
            ..LoaderConfig::eval(2)
        },
    ] {
        assert!(Loader::from_arc(ds.clone(), cfg, Device::Cpu).is_err());
    }
}
