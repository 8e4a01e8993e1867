//! The camera path (model.md §6) against PIL's, to the bit: libjpeg-turbo's JPEG round trip
//! at quality 95 and PIL's antialiased Lanczos, on frames of the sizes cameras stream and on
//! odd ones. The fixtures are PIL's outputs for the same procedural frames
//! (`tools/make_image_fixtures.py`); the PyTorch trainer reads images through that PIL path,
//! so these tests are what keeps its batches and `tacfilm train`'s equal.

use image::RgbImage;
use std::path::PathBuf;
use tacfilm::preprocess;

/// `frame` of tools/make_image_fixtures.py, integer for integer.
fn frame(w: u32, h: u32) -> RgbImage {
    let (wi, hi) = (w as i64, h as i64);
    RgbImage::from_fn(w, h, |x, y| {
        let (x, y) = (x as i64, y as i64);
        let mut px = [0u8; 3];
        for (c, p) in px.iter_mut().enumerate() {
            let c = c as i64;
            let grad = (x * 255 / (wi - 1).max(1) + y * 128 / (hi - 1).max(1) + 60 * c) % 256;
            let xor = (x * (3 + c)) ^ (y * (5 - c));
            let xor = xor & 255;
            let mut v = if x < wi / 2 { grad } else { xor };
            let (cx, cy, r) = (wi * 2 / 3, hi / 3, (wi.min(hi) / 5).max(1));
            if (x - cx).pow(2) + (y - cy).pow(2) < r * r {
                v = if c == 1 { 50 } else { 250 };
            }
            let hsh = (x * 73856093 ^ y * 19349663 ^ (c + 1) * 83492791) & 0xFFFF_FFFF;
            v += ((hsh >> 8) % 41) - 20;
            *p = v.clamp(0, 255) as u8;
        }
        image::Rgb(px)
    })
}

fn fixture(name: &str) -> RgbImage {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/images")
        .join(name);
    image::open(&p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgb8()
}

/// How many of the samples differ, and by at most how much.
fn differences(got: &[u8], want: &[u8]) -> (usize, u8) {
    assert_eq!(got.len(), want.len());
    got.iter().zip(want).fold((0, 0), |(n, m), (a, b)| {
        let d = a.abs_diff(*b);
        (n + (d > 0) as usize, m.max(d))
    })
}

#[test]
fn the_jpeg_round_trip_is_libjpeg_turbos_to_the_bit() {
    for (w, h) in [(64, 64), (63, 47), (17, 9), (4, 3), (33, 18)] {
        let got = preprocess::jpeg_round_trip(&frame(w, h), 95);
        let want = fixture(&format!("jpeg_{w}x{h}.png"));
        let (n, max) = differences(got.as_raw(), want.as_raw());
        assert_eq!(
            (n, max),
            (0, 0),
            "{w}×{h}: {n} of {} samples differ from PIL's, by up to {max}",
            want.as_raw().len()
        );
    }
    // The fixtures tell qualities apart: one step down changes the pixels.
    let q94 = preprocess::jpeg_round_trip(&frame(64, 64), 94);
    assert_ne!(
        differences(q94.as_raw(), fixture("jpeg_64x64.png").as_raw()).0,
        0
    );
}

#[test]
fn camera_frames_of_every_size_give_pils_bytes() {
    let sizes = [
        (64, 64),
        (320, 240),
        (640, 480),
        (1280, 720),
        (240, 320),
        (63, 47),
        (17, 9),
        (4, 3),
        (225, 224),
    ];
    for (w, h) in sizes {
        let img = frame(w, h);
        for s in [224usize, 28] {
            let got = preprocess::camera_image(&img, s, false).unwrap();
            let want = fixture(&format!("camera_{w}x{h}_to_{s}.png"));
            let (n, max) = differences(&got, want.as_raw());
            assert_eq!(
                (n, max),
                (0, 0),
                "{w}×{h} → {s}²: {n} of {} samples differ from PIL's, by up to {max}",
                got.len()
            );
        }
    }
}

#[test]
fn an_image_already_the_towers_size_is_untouched() {
    let img = frame(224, 224);
    assert_eq!(
        preprocess::camera_image(&img, 224, false).unwrap(),
        img.as_raw().clone()
    );
}

#[test]
fn logged_jpeg_frames_decode_to_pils_pixels() {
    for name in [
        "logged_160x120_q90",
        "logged_63x47_q75_444",
        "logged_63x47_q85_422",
        "logged_160x120_progressive",
    ] {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/images");
        let bytes = std::fs::read(dir.join(format!("{name}.jpg"))).unwrap();
        let got = tacfilm::log::decode_logged_image(&bytes, name).unwrap();
        let want = fixture(&format!("{name}.png"));
        assert_eq!(got.dimensions(), want.dimensions(), "{name}");
        let (n, max) = differences(got.as_raw(), want.as_raw());
        assert_eq!(
            (n, max),
            (0, 0),
            "{name}: {n} samples differ from PIL's, by up to {max}"
        );
    }
}

#[test]
fn a_jpeg_cut_short_or_not_an_image_is_refused_by_name() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/images");
    let bytes = std::fs::read(dir.join("logged_160x120_q90.jpg")).unwrap();
    let e = tacfilm::log::decode_logged_image(&bytes[..bytes.len() / 2], "frame 7 /camera/wrist")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("frame 7 /camera/wrist") && e.contains("cut short"),
        "{e}"
    );
    let mut garbage = vec![0xFF, 0xD8, 0xFF, 0xE0];
    garbage.extend_from_slice(b"not a JPEG at all, though it starts like one \xff\xda \xff\xd9");
    garbage.extend_from_slice(&[0xFF, 0xDA, 0, 0, 0xFF, 0xD9]);
    let e = tacfilm::log::decode_logged_image(&garbage, "frame 8")
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("frame 8: undecodable image"), "{e}");
    let e = tacfilm::log::decode_logged_image(b"GIF89a", "frame 9")
        .unwrap_err()
        .to_string();
    assert!(e.contains("neither JPEG nor PNG"), "{e}");
}
