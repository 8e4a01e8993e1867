//! Tuning is an explicit step: `GpuOps::new` reads no cache and times nothing, `autotune`
//! (or `kernel_check::tuned`) does, and guard mode, `autotune: false` and blockings fixed in the
//! options keep their meaning. A cache file written here stands in for a measurement, so
//! nothing is timed. (Its own test binary: it sets `TACFILM_CACHE_DIR`.)

use kernels_test::{env_options, gpu_or_skip};
use tacfilm::gpu::{tune, GpuOps, GpuOptions, LinearTuning, TuningSource, TILED_SHAPES};

#[test]
fn only_autotune_reads_the_tuning_cache() {
    let opts = GpuOptions {
        guard: false,
        autotune: true,
        ..env_options()
    };
    if gpu_or_skip(opts.clone()).is_none() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("tacfilm-autotune-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::env::set_var("TACFILM_CACHE_DIR", &dir);

    let gpu = GpuOps::new(&opts).unwrap();
    assert_eq!(gpu.tuning_source(), TuningSource::Default);
    assert_eq!(gpu.tuning(), LinearTuning::default());
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "new wrote a cache"
    );

    // A cached choice that differs from the defaults in both blockings.
    let cached = LinearTuning {
        direct_rows: 16,
        tiled: TILED_SHAPES[3],
        reg: None,
        coop: false,
    };
    assert_ne!(cached, LinearTuning::default());
    let info = gpu.info();
    let path = tune::cache_path(&dir, info);
    // The fields `tune::cached` reads (key and tuning) and the rest of the file's shape.
    let t = cached.tiled;
    let file = format!(
        r#"{{"adapter": "test", "backend": "test", "driver": "test", "key": "{}",
            "tuning": {{"direct_rows": {}, "tiled": {{"wg_x": {}, "wg_y": {}, "bk": {}}}}},
            "timings_ms": [], "shape_mkn": [0, 0, 0]}}"#,
        tune::cache_key(info),
        cached.direct_rows,
        t.wg_x,
        t.wg_y,
        t.bk
    );
    std::fs::write(&path, file).unwrap();

    let fresh = GpuOps::new(&opts).unwrap();
    assert_eq!(
        fresh.tuning(),
        LinearTuning::default(),
        "new read the cache"
    );
    assert_eq!(
        tacfilm::kernel_check::autotune(&fresh),
        TuningSource::Cached(path.clone())
    );
    assert_eq!(fresh.tuning(), cached);

    let tuned = tacfilm::kernel_check::tuned(&opts).unwrap();
    assert_eq!(tuned.tuning_source(), TuningSource::Cached(path.clone()));
    assert_eq!(tuned.tuning(), cached);

    // Guard mode and `autotune: false` keep the defaults even when asked to tune.
    for off in [
        GpuOptions {
            guard: true,
            ..opts.clone()
        },
        GpuOptions {
            autotune: false,
            ..opts.clone()
        },
    ] {
        let g = tacfilm::kernel_check::tuned(&off).unwrap();
        assert_eq!(g.tuning_source(), TuningSource::Default);
        assert_eq!(g.tuning(), LinearTuning::default());
    }

    // A blocking fixed in the options wins over the cache; the other one is tuned.
    let fixed = tacfilm::kernel_check::tuned(&GpuOptions {
        linear_direct_rows: Some(4),
        ..opts.clone()
    })
    .unwrap();
    assert_eq!(fixed.tuning_source(), TuningSource::Options);
    assert_eq!(
        fixed.tuning(),
        LinearTuning {
            direct_rows: 4,
            ..cached
        }
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
