//! The load's progress counts the bytes of weights read and handed to the backend: the total
//! told up front is what the load then reports, tensor by tensor, and it is the size of the
//! tensors the policy holds, on the CPU and on the GPU.

use std::cell::{Cell, RefCell};
use std::path::{Path, PathBuf};
use tacfilm::checkpoint::config::{ConfigOverrides, Fusion, PolicyConfig, PosEmbed};
use tacfilm::checkpoint::WeightStore;
use tacfilm::cpu::CpuOps;
use tacfilm::gpu::{device::AdapterChoice, GpuOps, GpuOptions};
use tacfilm::load::Checkpoint;
use tacfilm::model::{LoadObserver, Policy};
use tacfilm::ops::{Act, AttnParams, HostWeight, Ops, RopeParams};
use tacfilm::DType;

/// What a load told its observer.
#[derive(Default)]
struct Recorder {
    total: Cell<Option<u64>>,
    /// Bytes reported so far, after each report.
    steps: RefCell<Vec<u64>>,
    done: Cell<u64>,
}

impl LoadObserver for Recorder {
    fn begin(&self, total_bytes: u64) {
        assert!(self.total.get().is_none(), "begin told twice");
        assert_eq!(self.done.get(), 0, "begin after the first tensor");
        self.total.set(Some(total_bytes));
    }

    fn uploaded(&self, name: &str, bytes: u64) {
        assert!(self.total.get().is_some(), "{name} uploaded before begin");
        assert!(bytes > 0, "{name}: an upload of no bytes reported");
        self.done.set(self.done.get() + bytes);
        self.steps.borrow_mut().push(self.done.get());
    }
}

/// A backend that adds up what it is handed: weights in their stored bytes, f32 uploads by
/// element (the caller knows the dtype they were stored in).
struct Tally<'a, O: Ops> {
    ops: &'a O,
    weight_bytes: Cell<u64>,
    f32_values: Cell<u64>,
}

impl<'a, O: Ops> Tally<'a, O> {
    fn new(ops: &'a O) -> Self {
        Tally {
            ops,
            weight_bytes: Cell::new(0),
            f32_values: Cell::new(0),
        }
    }
}

impl<O: Ops> Ops for Tally<'_, O> {
    type Tensor = O::Tensor;
    type Weight = O::Weight;

    fn describe(&self) -> String {
        self.ops.describe()
    }
    fn upload(&self, data: &[f32], rows: usize, cols: usize) -> anyhow::Result<O::Tensor> {
        self.f32_values
            .set(self.f32_values.get() + data.len() as u64);
        self.ops.upload(data, rows, cols)
    }
    fn download(&self, t: &O::Tensor) -> anyhow::Result<Vec<f32>> {
        self.ops.download(t)
    }
    fn shape(&self, t: &O::Tensor) -> (usize, usize) {
        self.ops.shape(t)
    }
    fn upload_weight(&self, w: &HostWeight<'_>) -> anyhow::Result<O::Weight> {
        self.weight_bytes
            .set(self.weight_bytes.get() + w.bytes.len() as u64);
        self.ops.upload_weight(w)
    }
    fn weight_shape(&self, w: &O::Weight) -> (usize, usize) {
        self.ops.weight_shape(w)
    }
    fn linear(
        &self,
        x: &O::Tensor,
        w: &O::Weight,
        b: Option<&O::Tensor>,
        act: Act,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.linear(x, w, b, act)
    }
    fn lora_linear(
        &self,
        x: &O::Tensor,
        w: &O::Weight,
        b: Option<&O::Tensor>,
        a: &O::Weight,
        bm: &O::Weight,
        s: f32,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.lora_linear(x, w, b, a, bm, s)
    }
    fn patch_embed(
        &self,
        img: &O::Tensor,
        h: usize,
        w: usize,
        p: usize,
        wt: &O::Weight,
        b: &O::Tensor,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.patch_embed(img, h, w, p, wt, b)
    }
    fn layernorm(
        &self,
        x: &O::Tensor,
        w: &O::Tensor,
        b: &O::Tensor,
        eps: f32,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.layernorm(x, w, b, eps)
    }
    fn layernorm_film(
        &self,
        x: &O::Tensor,
        w: &O::Tensor,
        b: &O::Tensor,
        g: &O::Tensor,
        be: &O::Tensor,
        eps: f32,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.layernorm_film(x, w, b, g, be, eps)
    }
    fn rmsnorm(&self, x: &O::Tensor, w: &O::Tensor, eps: f32) -> anyhow::Result<O::Tensor> {
        self.ops.rmsnorm(x, w, eps)
    }
    fn attention(
        &self,
        q: &O::Tensor,
        k: &O::Tensor,
        v: &O::Tensor,
        p: &AttnParams,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.attention(q, k, v, p)
    }
    fn rope(&self, x: &O::Tensor, p: &RopeParams) -> anyhow::Result<O::Tensor> {
        self.ops.rope(x, p)
    }
    fn activation(&self, x: &O::Tensor, act: Act) -> anyhow::Result<O::Tensor> {
        self.ops.activation(x, act)
    }
    fn silu_mul(&self, gu: &O::Tensor) -> anyhow::Result<O::Tensor> {
        self.ops.silu_mul(gu)
    }
    fn residual(
        &self,
        x: &O::Tensor,
        y: &O::Tensor,
        s: Option<&O::Tensor>,
    ) -> anyhow::Result<O::Tensor> {
        self.ops.residual(x, y, s)
    }
    fn film(&self, x: &O::Tensor, g: &O::Tensor, b: &O::Tensor) -> anyhow::Result<O::Tensor> {
        self.ops.film(x, g, b)
    }
    fn mean_tokens(&self, x: &O::Tensor) -> anyhow::Result<O::Tensor> {
        self.ops.mean_tokens(x)
    }
    fn concat_tokens(&self, parts: &[&O::Tensor]) -> anyhow::Result<O::Tensor> {
        self.ops.concat_tokens(parts)
    }
    fn concat_channels(&self, parts: &[&O::Tensor]) -> anyhow::Result<O::Tensor> {
        self.ops.concat_channels(parts)
    }
    fn reshape(&self, x: &O::Tensor, rows: usize, cols: usize) -> anyhow::Result<O::Tensor> {
        self.ops.reshape(x, rows, cols)
    }
    fn slice_tokens(&self, x: &O::Tensor, start: usize, len: usize) -> anyhow::Result<O::Tensor> {
        self.ops.slice_tokens(x, start, len)
    }
    fn gather_rows(&self, table: &O::Weight, ids: &[u32]) -> anyhow::Result<O::Tensor> {
        self.ops.gather_rows(table, ids)
    }
}

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("expected.json").exists())
        .collect();
    v.sort();
    assert!(v.len() >= 8, "expected the fixture checkpoints");
    v
}

/// f32 values a load uploads that come from no checkpoint tensor: Sparsh's sinusoidal
/// positions, computed at load.
fn computed_values(cfg: &PolicyConfig) -> u64 {
    match &cfg.tactile {
        Some(t) if cfg.fusion != Fusion::None && t.pos == PosEmbed::Sinusoidal => {
            (t.num_patches() * t.embed_dim) as u64
        }
        _ => 0,
    }
}

/// Load `store` on `ops` with a recorder and check what it was told: a total > 0 up front,
/// reports that only grow and end on the total exactly, and, where every tensor has one
/// dtype, a total equal to the bytes the backend was handed (unmerged). Returns the total and,
/// for a store of one dtype, the bytes the backend was handed.
fn check_load<O: Ops>(
    ops: &O,
    what: &str,
    store: &WeightStore,
    cfg: &PolicyConfig,
    merge_lora: bool,
) -> (u64, Option<u64>) {
    let tally = Tally::new(ops);
    let rec = Recorder::default();
    Policy::load_observed(&tally, store, cfg, merge_lora, &rec)
        .unwrap_or_else(|e| panic!("{what}: {e:#}"));
    let total = rec
        .total
        .get()
        .unwrap_or_else(|| panic!("{what}: no total"));
    assert!(total > 0, "{what}: a load of no bytes");
    let steps = rec.steps.borrow();
    assert!(steps.len() > 1, "{what}: {} reports", steps.len());
    assert!(
        steps.windows(2).all(|w| w[0] < w[1]),
        "{what}: progress went back"
    );
    assert_eq!(
        *steps.last().unwrap(),
        total,
        "{what}: the reports end off the total"
    );
    // The bytes of the tensors the policy holds, as the backend received them. Merging LoRA
    // reads A and B, which the policy does not hold, so only the unmerged load compares.
    let dtypes: Vec<DType> = if store.is_random() {
        vec![DType::BF16]
    } else {
        store.dtypes("")
    };
    let held = (dtypes.len() == 1).then(|| {
        let f32_values = tally.f32_values.get() - computed_values(cfg);
        tally.weight_bytes.get() + f32_values * dtypes[0].size_bytes() as u64
    });
    if let (false, Some(held)) = (merge_lora, held) {
        assert_eq!(
            total, held,
            "{what}: counted {total} bytes, the backend was handed {held}"
        );
    }
    eprintln!("{what}: {total} bytes in {} uploads", steps.len());
    (total, held)
}

fn check_every_fixture<O: Ops>(ops: &O, backend: &str) {
    let mut compared = 0;
    for dir in fixtures() {
        let name = dir.file_name().unwrap().to_string_lossy().into_owned();
        let ck = Checkpoint::open(&dir, &ConfigOverrides::default())
            .unwrap_or_else(|e| panic!("{name}: {e:#}"));
        let (total, _) = check_load(ops, &format!("{backend} {name}"), &ck.store, &ck.cfg, false);
        let (merged, _) = check_load(
            ops,
            &format!("{backend} {name} merged"),
            &ck.store,
            &ck.cfg,
            true,
        );
        // Merged or not, LoRA's factors are read: the same bytes.
        assert_eq!(merged, total, "{name}: merging LoRA read other bytes");
        compared += (ck.store.dtypes("").len() == 1) as usize;
    }
    assert!(compared >= 4, "only {compared} fixtures of one dtype");
    let ck = Checkpoint::random("tiny-tacfilm", 7).unwrap();
    check_load(ops, &format!("{backend} random"), &ck.store, &ck.cfg, false);
}

#[test]
fn cpu_load_counts_the_bytes_the_policy_holds() {
    check_every_fixture(&CpuOps::new(), "cpu");
}

#[test]
fn gpu_load_counts_the_bytes_the_policy_holds() {
    let gpu = match GpuOps::new(&GpuOptions {
        adapter: AdapterChoice::from_flag_or_env(None),
        ..Default::default()
    }) {
        Ok(g) => g,
        Err(e) => {
            assert!(
                !std::env::var("CI").is_ok_and(|v| v == "true"),
                "CI=true and no GPU adapter: {e:#}"
            );
            eprintln!("SKIPPED: no GPU adapter ({e:#})");
            return;
        }
    };
    check_every_fixture(&gpu, "gpu");
}

/// The load without an observer builds the same policy: the counting changes no value.
#[test]
fn an_observed_load_steps_as_a_plain_one() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/film_pre_all");
    let ck = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
    let cpu = CpuOps::new();
    let inputs = tacfilm::model::StepInputs::stand_in(&ck.cfg);
    let plain = Policy::load(&cpu, &ck.store, &ck.cfg).unwrap();
    let observed =
        Policy::load_observed(&cpu, &ck.store, &ck.cfg, false, &Recorder::default()).unwrap();
    assert_eq!(
        plain.step(&cpu, &inputs).unwrap().normalized,
        observed.step(&cpu, &inputs).unwrap().normalized
    );
}

/// LoRA layers count their factors: the unmerged policy holds them, the merged one reads them
/// to fold them in (the same bytes read, fewer held).
#[test]
fn lora_factors_are_counted() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/film_pre_all");
    let mut ck = Checkpoint::open(&dir, &ConfigOverrides::default()).unwrap();
    assert_eq!(ck.store.dtypes(""), vec![DType::F32]);
    let (plain, _) = check_load(&CpuOps::new(), "plain", &ck.store, &ck.cfg, false);
    let names: Vec<String> = ck
        .store
        .names()
        .filter(|n| n.ends_with("self_attn.q_proj.weight"))
        .cloned()
        .collect();
    assert!(!names.is_empty());
    let r = 2;
    let mut factors = 0u64;
    for n in names {
        let p = n.strip_suffix(".weight").unwrap();
        let shape = ck.store.info(&n).unwrap().shape.clone();
        let (out, inp) = (shape[0], shape[1]);
        let bytes = ck.store.linear(&n, out, inp).unwrap().bytes.into_owned();
        let base = format!("{p}.base_layer.weight");
        ck.store.insert(&base, DType::F32, shape, bytes);
        let a = DType::F32.encode(&vec![0.01; r * inp]);
        let b = DType::F32.encode(&vec![-0.02; out * r]);
        factors += (a.len() + b.len()) as u64;
        ck.store.insert(
            &format!("{p}.lora_A.default.weight"),
            DType::F32,
            vec![r, inp],
            a,
        );
        ck.store.insert(
            &format!("{p}.lora_B.default.weight"),
            DType::F32,
            vec![out, r],
            b,
        );
    }
    let cpu = CpuOps::new();
    let (unmerged, held) = check_load(&cpu, "lora", &ck.store, &ck.cfg, false);
    let (merged, merged_held) = check_load(&cpu, "lora merged", &ck.store, &ck.cfg, true);
    assert_eq!(unmerged, plain + factors, "the factors are counted once");
    assert_eq!(merged, unmerged, "merging reads the same bytes");
    assert_eq!(
        merged_held.unwrap(),
        held.unwrap() - factors,
        "the merged policy holds no factors"
    );
}
