//! The published tactile encoders from their released files (tools/make_tactile_fixtures.py):
//! DIGIT preprocessing on real-size 320×240 frames against the upstream torchvision/PIL
//! operations, and one policy per encoder (T3, Sparsh-MAE, -I-JEPA, -DINO) converted (the
//! code behind `tacfilm convert-tactile`) from its published key layout and checked against the float64
//! PyTorch chunk.

use std::path::{Path, PathBuf};
use tacfilm::checkpoint::config::ConfigOverrides;
use tacfilm::cpu::CpuOps;
use tacfilm::load::{load_and_step, Checkpoint};
use tacfilm::model::StepInputs;
use tacfilm::preprocess;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tactile")
}

fn expected_tensor(name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(root().join("preprocess/expected.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor(name).unwrap();
    let vals = match v.dtype() {
        safetensors::Dtype::U8 => v.data().iter().map(|&b| b as f32 / 255.0).collect(),
        safetensors::Dtype::F32 => v
            .data()
            .chunks(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        d => panic!("{name}: dtype {d:?}"),
    };
    (v.shape().to_vec(), vals)
}

fn frame(name: &str) -> image::RgbImage {
    preprocess::load_rgb(&root().join("preprocess").join(name)).unwrap()
}

fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .fold(0.0, f64::max)
}

/// Sparsh's input is 8-bit values over 255 on both sides: the same bytes, so the same floats
/// (tolerance 0). PIL's bilinear resample is integer arithmetic, reproduced to the bit.
#[test]
fn sparsh_preprocessing_matches_upstream_on_digit_frames() {
    let (bg, cur, prev) = (frame("bg.png"), frame("frame.png"), frame("frame_prev.png"));
    assert_eq!(
        cur.dimensions(),
        (320, 240),
        "a real-size landscape DIGIT frame"
    );
    for s in [224usize, 32] {
        let got = preprocess::tactile_input(&cur, &prev, Some(&bg), s).unwrap();
        let (shape, want) = expected_tensor(&format!("sparsh_{s}_u8"));
        assert_eq!(shape, vec![6, s, s]);
        let e = max_abs(&got, &want);
        eprintln!("sparsh {s}: max-abs {e:e}");
        assert_eq!(e, 0.0, "Sparsh input at {s} differs from upstream by {e}");
    }
}

/// T3: torchvision's Resize/CenterCrop on the PIL image (8-bit, reproduced to the bit), then
/// `/255` and `(x − mean)/std` in f32 in torchvision's order: the same f32 operations, so the
/// bound is one f32 rounding of values of size ≲ 3 (written down: 1e-6).
#[test]
fn t3_preprocessing_matches_upstream_on_a_digit_frame() {
    let cur = frame("frame.png");
    let imagenet = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
    let custom = ([0.52f32, 0.47, 0.44], [0.21f32, 0.25, 0.23]);
    for (s, name, (mean, std)) in [
        (224usize, "t3_224", imagenet),
        (32, "t3_32", imagenet),
        (32, "t3_stats_32", custom),
    ] {
        let got = preprocess::t3_input(&cur, s, &mean, &std).unwrap();
        let (shape, want) = expected_tensor(name);
        assert_eq!(shape, vec![3, s, s]);
        let e = max_abs(&got, &want);
        eprintln!("{name}: max-abs {e:e}");
        assert!(e <= 1e-6, "{name}: T3 input differs from upstream by {e}");
    }
}

fn cases() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(root())
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("expected.json").exists() && p.join("released").exists())
        .collect();
    v.sort();
    assert_eq!(
        v.len(),
        4,
        "T3 and the three Sparsh variants under {}",
        root().display()
    );
    v
}

/// Copy a case to a scratch directory and convert its released encoder there with the CLI.
fn convert(dir: &Path) -> (PathBuf, serde_json::Value) {
    let name = dir.file_name().unwrap().to_string_lossy().into_owned();
    let out = std::env::temp_dir().join(format!("tacfilm-tactile-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).unwrap();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), out.join(e.file_name())).unwrap();
        }
    }
    let exp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let rel = &exp["released"];
    use tacfilm::checkpoint::tactile::{convert, write, Options, Source};
    let (src, opts) = match rel["ckpt"].as_str() {
        Some(ckpt) => (
            Source::Sparsh {
                ckpt: dir.join(ckpt),
                variant: None,
            },
            Options {
                num_heads: Some(2),
                img_size: Some(32),
                ..Default::default()
            },
        ),
        None => (
            Source::T3 {
                encoder: dir.join(rel["encoder"].as_str().unwrap()),
                trunk: dir.join(rel["trunk"].as_str().unwrap()),
            },
            Options {
                num_heads: Some(2),
                img_mean: Some([0.52, 0.47, 0.44]),
                img_std: Some([0.21, 0.25, 0.23]),
                ..Default::default()
            },
        ),
    };
    let c = convert(&src, &opts).unwrap_or_else(|e| panic!("{name}: {e:#}"));
    write(&c, &out.join("tactile_encoder.safetensors")).unwrap();
    eprintln!(
        "{name}: {} tensors, skipped as opaque: {:?}",
        c.tensors.len(),
        c.skipped_globals
    );
    let block = c.block.clone();
    (out, block)
}

#[test]
fn released_encoders_convert_and_match_pytorch() {
    let cpu = CpuOps::new();
    for dir in cases() {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let (out, block) = convert(&dir);
        let tac: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("tacfilm.json")).unwrap())
                .unwrap();
        assert_eq!(
            block, tac["tactile_encoder"],
            "{name}: the printed tactile_encoder block is not the fixture's"
        );
        let exp: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap())
                .unwrap();
        let ck = Checkpoint::open(&out, &ConfigOverrides::default())
            .unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let t = ck.cfg.tactile.clone().unwrap();
        let img = |k: &str| preprocess::load_rgb(&dir.join(exp[k].as_str().unwrap())).unwrap();
        let tactile = preprocess::tactile_encoder_input(
            &t,
            &img("tactile"),
            &img("tactile_prev"),
            Some(&img("tactile_bg")),
        )
        .unwrap();
        let images = vec![preprocess::camera_image(
            &preprocess::load_rgb(&dir.join("image0.png")).unwrap(),
            ck.cfg.towers[0].img_size,
            false,
        )
        .unwrap()];
        let ids: Vec<u32> = exp["input_ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        let k = ck.cfg.chunk * ck.cfg.action_dim;
        let prompt = ids[..ids.len() - k - 1].to_vec();
        let inputs = StepInputs {
            images,
            tactile: Some(tactile),
            proprio: Some(
                exp["proprio"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|v| v.as_f64().unwrap() as f32)
                    .collect(),
            ),
            prompt_ids: prompt,
        };
        let (chunk, _) =
            load_and_step(&cpu, &ck, &inputs).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let want: Vec<f64> = exp["normalized_actions"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()))
            .collect();
        let got: Vec<f64> = chunk
            .normalized
            .iter()
            .flatten()
            .map(|&v| v as f64)
            .collect();
        let e = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!("cpu {name:<26} normalized max-abs {e:.2e}");
        // The fixtures' contract bound for f32 weights (tests/fixtures.rs).
        assert!(
            e <= 1e-4,
            "{name}: normalized actions off by {e:e} (bound 1e-4)"
        );
        let _ = std::fs::remove_dir_all(&out);
    }
}

/// Bad input is one clear line: a missing file, a T3 encoder given as a Sparsh checkpoint.
#[test]
fn convert_tactile_refuses_bad_input_in_one_line() {
    use tacfilm::checkpoint::tactile::{convert, Options, Source};
    let one_line = |src: Source| {
        let e = convert(&src, &Options::default()).err().unwrap();
        let msg = format!("{e:#}");
        assert!(!msg.contains('\n'), "{msg}");
        msg
    };
    let missing = std::env::temp_dir().join("tacfilm-no-such-file.ckpt");
    one_line(Source::Sparsh {
        ckpt: missing,
        variant: None,
    });
    let t3 = cases()
        .into_iter()
        .find(|p| p.ends_with("t3_film"))
        .unwrap();
    let msg = one_line(Source::Sparsh {
        ckpt: t3.join("released/encoders/digit.pth"),
        variant: None,
    });
    assert!(msg.contains("takes 3 channels"), "{msg}");
    let dino = cases()
        .into_iter()
        .find(|p| p.ends_with("sparsh_dino_film"))
        .unwrap();
    let msg = one_line(Source::Sparsh {
        ckpt: dino.join("released/dino.ckpt"),
        variant: Some(tacfilm::checkpoint::config::SparshVariant::Mae),
    });
    assert!(
        msg.contains("no Sparsh-mae encoder under `encoder.`"),
        "{msg}"
    );
}

/// model.md §3: T3 reads one RGB frame. `infer` on a T3 policy needs `--tactile` alone, and
/// ignores (saying so) a `--tactile-prev` given anyway: the chunk is the same.
#[test]
fn infer_on_a_t3_policy_needs_one_tactile_frame() {
    let fixture = cases()
        .into_iter()
        .find(|p| p.ends_with("t3_film"))
        .unwrap();
    let (t3, _) = convert(&fixture);
    let dir = std::env::temp_dir().join(format!("tacfilm-t3-one-frame-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (cur, other) = (dir.join("cur.png"), dir.join("other.png"));
    image::RgbImage::from_fn(40, 30, |x, y| {
        image::Rgb([(x * 6) as u8, (y * 8) as u8, 90])
    })
    .save(&cur)
    .unwrap();
    image::RgbImage::from_pixel(40, 30, image::Rgb([200, 10, 10]))
        .save(&other)
        .unwrap();
    let infer = |extra: &[&std::ffi::OsStr]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_tacfilm"))
            .arg("infer")
            .arg(&t3)
            .args([
                "--device",
                "cpu",
                "--json",
                "--proprio",
                "0,0,0,0,0",
                "--image",
            ])
            .arg(t3.join("image0.png"))
            .arg("--tactile")
            .arg(&cur)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (
            v["actions"].clone(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    let (one, _) = infer(&[]);
    assert!(one.is_array(), "{one}");
    let (two, said) = infer(&["--tactile-prev".as_ref(), other.as_os_str()]);
    assert_eq!(one, two, "the earlier frame changed a T3 policy's chunk");
    assert!(said.contains("--tactile-prev is ignored"), "{said}");
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&t3);
}
