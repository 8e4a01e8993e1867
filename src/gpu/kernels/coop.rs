//! `linear` on cooperative matrices (`shaders/linear_coop.wgsl`): tensor cores on Vulkan
//! (`VK_KHR_cooperative_matrix`), simdgroup matrices on Metal, through wgpu's experimental
//! `EXPERIMENTAL_COOPERATIVE_MATRIX`.
//!
//! The adapter lists the configurations it runs (`Adapter::cooperative_matrix_properties`);
//! WGSL only has square matrices (`coop_mat8x8`, `coop_mat16x16`), so only m = n = k entries
//! with an f32 accumulator and f16 or f32 inputs are kept (Vulkan also lists mixed sizes such as
//! 8×16×16, and f16 accumulators overflow at the 7B model's activations). Nothing checks at
//! shader creation that a configuration is one the adapter offers: running another is
//! undefined behaviour, which is why [`choose`] picks from the adapter's list only.
//!
//! No software adapter in CI has cooperative matrices, so every variant of the shader that
//! [`shader_variants`] lists is validated by naga there (`tests/naga_validate.rs`: parse,
//! validate with the feature's capabilities, SPIR-V and MSL), and the runtime checks the kernel
//! against the CPU reference on the user's device before using it (`gpu::verify`).

use super::{u32_of, weight_defines_with};
use crate::dtype::DType;
use crate::gpu::params::LinearParams;
use crate::gpu::{GpuOps, GpuTensor, GpuWeight};
use crate::ops::Act;
use crate::parity::tolerance::Tolerance;
use anyhow::{anyhow, ensure, Result};

/// The element type of the A and B matrices; C is always f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum CoopInput {
    F16,
    F32,
}

impl CoopInput {
    /// The WGSL scalar type.
    pub fn wgsl(self) -> &'static str {
        match self {
            CoopInput::F16 => "f16",
            CoopInput::F32 => "f32",
        }
    }

    fn bytes(self) -> u32 {
        match self {
            CoopInput::F16 => 2,
            CoopInput::F32 => 4,
        }
    }
}

/// One square configuration the adapter runs: `size`×`size`×`size`, A/B in `input`, C in f32,
/// on subgroups of at most `subgroup` invocations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub struct Config {
    pub size: u32,
    pub input: CoopInput,
    pub subgroup: u32,
}

impl Config {
    /// A short name for reports and the variant registry, e.g. `coop16x16-f16`.
    pub fn name(&self) -> String {
        format!("coop{0}x{0}-{1}", self.size, self.input.wgsl())
    }

    /// The device features the kernel needs in this configuration.
    pub fn features(&self) -> wgpu::Features {
        let f16 = match self.input {
            CoopInput::F16 => wgpu::Features::SHADER_F16,
            CoopInput::F32 => wgpu::Features::empty(),
        };
        wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX | f16
    }

    /// The accuracy the kernel is held to against the CPU reference in this configuration.
    /// With f16 inputs both X and W (unless already f16) are rounded to 11-bit significands
    /// (unit roundoff u = 2⁻¹¹): each product carries a relative error of variance ≈ 2u²/3, so
    /// a dot product of random-sign terms has NMSE ≈ 1.6e-7 whatever K; 1e-5 leaves 60× margin
    /// while a tile that reads the wrong rows gives NMSE ~1. The max-abs bound is for O(1)
    /// outputs: the error of one output has σ ≈ u·0.8 ≈ 4e-4, so 1e-2 is 25σ. f32 inputs are
    /// the tiled kernel's arithmetic in another order: the `linear` tolerance.
    pub fn tolerance(&self) -> Tolerance {
        match self.input {
            CoopInput::F16 => Tolerance {
                nmse: 1e-5,
                max_abs: 1e-2,
            },
            CoopInput::F32 => crate::parity::tolerance::tolerance(crate::ops::OpKind::Linear),
        }
    }
}

/// The square, f32-accumulating configurations among `props`, best first: f16 inputs before
/// f32 (twice the rate and half the staging), then 16×16 before 8×8 (fewer loads per FMA).
/// Duplicates (Vulkan lists saturating and plain accumulation apart) are dropped.
pub fn square_configs(props: &[wgpu::CooperativeMatrixProperties], subgroup: u32) -> Vec<Config> {
    use wgpu::CooperativeScalarType as S;
    let mut out: Vec<Config> = Vec::new();
    for p in props {
        if p.m_size != p.n_size || p.n_size != p.k_size || !matches!(p.m_size, 8 | 16) {
            continue;
        }
        if p.cr_type != S::F32 {
            continue;
        }
        let input = match p.ab_type {
            S::F16 => CoopInput::F16,
            S::F32 => CoopInput::F32,
            _ => continue,
        };
        let c = Config {
            size: p.m_size,
            input,
            subgroup,
        };
        if !out.contains(&c) {
            out.push(c);
        }
    }
    out.sort_by_key(|c| (c.input != CoopInput::F16, std::cmp::Reverse(c.size)));
    out
}

/// The configuration to run among `props` on a device with `features`, if any: the first of
/// [`square_configs`] whose features the device has, on subgroups of at most `subgroup`
/// invocations (the adapter's `subgroup_max_size`; 0 when it reports none).
pub fn choose(
    props: &[wgpu::CooperativeMatrixProperties],
    features: wgpu::Features,
    subgroup: u32,
) -> Option<Config> {
    if !features.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
        || !(4..=128).contains(&subgroup)
    {
        return None;
    }
    square_configs(props, subgroup)
        .into_iter()
        .find(|c| features.contains(c.features()))
}

/// The configuration `linear_coop` runs on this device, or `None` where the device was opened
/// without cooperative matrices (every software adapter, DX12, GL) or offers no square one.
pub fn coop_supported(ops: &GpuOps) -> Option<Config> {
    choose(
        &ops.dev.adapter.cooperative_matrix_properties(),
        ops.features(),
        ops.info().subgroup_max_size,
    )
}

/// How a workgroup is laid out: WARPS_M × WARPS_N subgroups, each TILES_M × TILES_N
/// accumulators, K staged BK at a time with rows padded by PAD elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tiling {
    pub warps_m: u32,
    pub warps_n: u32,
    pub tiles_m: u32,
    pub tiles_n: u32,
    pub bk: u32,
    pub pad: u32,
}

impl Tiling {
    /// Rows of Y per workgroup.
    pub fn bm(&self, c: &Config) -> u32 {
        self.warps_m * self.tiles_m * c.size
    }

    /// Columns of Y per workgroup.
    pub fn bn(&self, c: &Config) -> u32 {
        self.warps_n * self.tiles_n * c.size
    }

    /// Workgroup memory: the two staged blocks and one f32 C tile per warp.
    pub fn workgroup_bytes(&self, c: &Config) -> u32 {
        let lds = self.bk + self.pad;
        (self.bm(c) + self.bn(c)) * lds * c.input.bytes()
            + self.warps_m * self.warps_n * c.size * c.size * 4
    }

    pub fn invocations(&self, c: &Config) -> u32 {
        self.warps_m * self.warps_n * c.subgroup
    }
}

/// The layout for `c` within `limits`: 2×2 warps (1×1 if four subgroups exceed the
/// invocation limit) with 64×64 outputs each where the workgroup memory allows, fewer tiles
/// per warp otherwise. BK = 32 is two 16-deep or four 8-deep products per barrier pair. The
/// padding keeps every staged row and tile start on 16 bytes (Vulkan's alignment rule for
/// cooperative loads: the lesser of 16 bytes and one matrix row) while shifting consecutive
/// rows across banks: 8 f16 or 4 f32 elements.
pub fn tiling(c: &Config, limits: &wgpu::Limits) -> Result<Tiling> {
    let warps = if 4 * c.subgroup <= limits.max_compute_invocations_per_workgroup {
        2
    } else {
        1
    };
    let pad = 16 / c.input.bytes();
    let mut tiles = 64 / (warps * c.size);
    loop {
        let t = Tiling {
            warps_m: warps,
            warps_n: warps,
            tiles_m: tiles,
            tiles_n: tiles,
            bk: 32,
            pad,
        };
        if t.workgroup_bytes(c) <= limits.max_compute_workgroup_storage_size
            && t.invocations(c) <= limits.max_compute_invocations_per_workgroup
        {
            return Ok(t);
        }
        ensure!(
            tiles > 1,
            "{}: no tiling fits {} bytes of workgroup memory and {} invocations",
            c.name(),
            limits.max_compute_workgroup_storage_size,
            limits.max_compute_invocations_per_workgroup
        );
        tiles /= 2;
    }
}

/// The defines of one specialisation: configuration, layout, weight dtype and epilogue, as
/// `linear_impl` sets them for the other `linear` kernels. `shader_f16`: the device has
/// SHADER_F16 (f16 inputs require it, so it is always set with them).
pub fn defines(
    c: &Config,
    t: &Tiling,
    dtype: DType,
    shader_f16: bool,
    lora: bool,
    residual: bool,
) -> Vec<(&'static str, String)> {
    let mut d = weight_defines_with(dtype, shader_f16);
    if c.input == CoopInput::F16 {
        // The staged tiles are f16 whatever the weights are, so `enable f16;` is needed; with
        // SHADER_F16 on, f16 weights are read natively as well.
        for (k, v) in d.iter_mut() {
            if *k == "NATIVE_F16" {
                *v = "1".into();
            }
        }
    }
    let flag = |b: bool| if b { "1" } else { "0" }.to_string();
    d.push(("QUAD_IO", "0".into()));
    d.push(("LORA", flag(lora)));
    d.push(("RESIDUAL", flag(residual)));
    if residual {
        // Bindings are numbered densely: the residual pair follows LoRA's when present.
        let first = if lora { 7 } else { 5 };
        d.push(("RES_BINDING", first.to_string()));
        d.push(("RES_SCALE_BINDING", (first + 1).to_string()));
    }
    let mat = if c.size == 16 {
        "coop_mat16x16"
    } else {
        "coop_mat8x8"
    };
    for (k, v) in [
        ("COOP_MAT", mat.to_string()),
        ("COOP_AB", c.input.wgsl().to_string()),
        ("COOP_T", c.size.to_string()),
        ("COOP_SG", c.subgroup.to_string()),
        ("COOP_WARPS_M", t.warps_m.to_string()),
        ("COOP_WARPS_N", t.warps_n.to_string()),
        ("COOP_TILES_M", t.tiles_m.to_string()),
        ("COOP_TILES_N", t.tiles_n.to_string()),
        ("COOP_BK", t.bk.to_string()),
        ("COOP_PAD", t.pad.to_string()),
    ] {
        d.push((k, v));
    }
    d
}

/// One specialisation of `linear_coop.wgsl` the runtime can compile, for validation without
/// a device that runs it.
pub struct ShaderVariant {
    pub name: String,
    pub defines: Vec<(&'static str, String)>,
    /// What the device has when it compiles this variant (for the validator's capabilities).
    pub features: wgpu::Features,
    /// Whether Metal can run it (simdgroup matrices are 8×8 only), so MSL is generated too.
    pub metal: bool,
}

/// Every specialisation `linear_coop` can produce: each square configuration (8×8, 16×16;
/// f16 or f32 inputs) on the subgroup sizes adapters have (8 lavapipe and Intel, 16 Intel,
/// 32 NVIDIA, Apple and RDNA, 64 GCN), with the layouts of wgpu's default limits and of a
/// large-memory GPU, × every weight dtype with and without SHADER_F16 × epilogue (plain,
/// fused LoRA for the float dtypes, residual, both).
pub fn shader_variants() -> Vec<ShaderVariant> {
    let big = wgpu::Limits {
        max_compute_workgroup_storage_size: 49152,
        max_compute_invocations_per_workgroup: 1024,
        ..wgpu::Limits::default()
    };
    let mut out = Vec::new();
    for size in [8, 16] {
        for input in [CoopInput::F16, CoopInput::F32] {
            for subgroup in [8, 16, 32, 64] {
                let c = Config {
                    size,
                    input,
                    subgroup,
                };
                let mut layouts = Vec::new();
                for limits in [wgpu::Limits::default(), big.clone()] {
                    let t = tiling(&c, &limits).expect("every configuration fits some layout");
                    if !layouts.contains(&t) {
                        layouts.push(t);
                    }
                }
                for t in &layouts {
                    for dtype in DType::ALL.into_iter().chain(DType::QUANT) {
                        for shader_f16 in [false, true] {
                            if c.input == CoopInput::F16 && !shader_f16 {
                                continue;
                            }
                            for (lora, residual) in
                                [(false, false), (true, false), (false, true), (true, true)]
                            {
                                // Fused LoRA reads B in W's dtype through `w_decode`; LoRA
                                // factors are never block-quantized (`lora_linear` falls back
                                // to two products when the dtypes differ).
                                if lora && dtype.is_quantized() {
                                    continue;
                                }
                                let mut features = c.features();
                                if shader_f16 {
                                    features |= wgpu::Features::SHADER_F16;
                                }
                                out.push(ShaderVariant {
                                    name: format!(
                                        "{} sg{subgroup} {}x{} tiles {} f16:{shader_f16} lora:{lora} residual:{residual}",
                                        c.name(),
                                        t.bm(&c),
                                        t.bn(&c),
                                        dtype.name(),
                                    ),
                                    defines: defines(&c, t, dtype, shader_f16, lora, residual),
                                    features,
                                    metal: size == 8 && subgroup == 32,
                                });
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// `act(x·Wᵀ + b)`, with LoRA's `s·T·Bᵀ` (`lora`: T = x·Aᵀ, B, s) or a residual
/// `res + scale ⊙ y` (`residual`) fused into the epilogue, on cooperative matrices: the
/// arguments of `linear_impl`, whose callers have checked the shapes. Fails where the device
/// has no square configuration ([`coop_supported`]).
pub fn linear_coop(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    bias: Option<&GpuTensor>,
    act: Act,
    lora: Option<(&GpuTensor, &GpuWeight, f32)>,
    residual: Option<(&GpuTensor, Option<&GpuTensor>)>,
) -> Result<GpuTensor> {
    let c = coop_supported(ops).ok_or_else(|| {
        anyhow!(
            "linear_coop: {} was opened without a square cooperative-matrix configuration",
            ops.info().name
        )
    })?;
    let t = tiling(&c, &ops.dev.limits)?;
    let (m, k, n_total) = (x.rows, x.cols, w.rows);
    u32_of(m * k, "linear input elements")?;
    u32_of(m * n_total, "linear output elements")?;
    let y = ops.alloc(m, n_total)?;
    let defines = defines(
        &c,
        &t,
        w.dtype,
        ops.has(wgpu::Features::SHADER_F16),
        lora.is_some(),
        residual.is_some(),
    );
    let (bm, bn) = (t.bm(&c), t.bn(&c));
    for chunk in &w.chunks {
        let params = LinearParams {
            m: m as u32,
            n: chunk.rows as u32,
            k: k as u32,
            n_total: n_total as u32,
            n_offset: chunk.row0 as u32,
            act: act.code(),
            has_bias: bias.is_some() as u32,
            lora_rank: lora.map_or(0, |(t, _, _)| t.cols as u32),
            lora_scale: lora.map_or(0.0, |(_, _, s)| s),
            res_has_scale: residual.is_some_and(|(_, s)| s.is_some()) as u32,
        };
        let mut binds = vec![
            x.read(),
            chunk.read(),
            bias.map_or_else(|| ops.dummy(), |b| b.read()),
            y.write(),
        ];
        if let Some((t, b, _)) = lora {
            binds.push(t.read());
            binds.push(b.chunks[0].read());
        }
        if let Some((r, s)) = residual {
            binds.push(r.read());
            binds.push(s.map_or_else(|| ops.dummy(), |s| s.read()));
        }
        ops.dispatch(
            "linear_coop",
            &defines,
            bytemuck::bytes_of(&params),
            &binds,
            [(chunk.rows as u32).div_ceil(bn), (m as u32).div_ceil(bm), 1],
        )?;
    }
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;
    use wgpu::CooperativeScalarType as S;

    fn prop(m: u32, n: u32, k: u32, ab: S, cr: S) -> wgpu::CooperativeMatrixProperties {
        wgpu::CooperativeMatrixProperties {
            m_size: m,
            n_size: n,
            k_size: k,
            ab_type: ab,
            cr_type: cr,
            saturating_accumulation: false,
        }
    }

    #[test]
    fn only_square_f32_accumulating_configurations_are_chosen() {
        let coop = wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
        let f16 = wgpu::Features::SHADER_F16;
        // What an Arc B570 reports: nothing WGSL can express.
        let arc = [prop(8, 16, 16, S::F16, S::F32)];
        assert_eq!(choose(&arc, coop | f16, 16), None);
        // NVIDIA-like: mixed sizes, f16 accumulation and 16×16 f16→f32.
        let nv = [
            prop(16, 8, 16, S::F16, S::F32),
            prop(16, 16, 16, S::F16, S::F16),
            prop(16, 16, 16, S::F16, S::F32),
            prop(16, 16, 16, S::F16, S::F32),
        ];
        let c = choose(&nv, coop | f16, 32).unwrap();
        assert_eq!((c.size, c.input, c.subgroup), (16, CoopInput::F16, 32));
        assert_eq!(square_configs(&nv, 32).len(), 1);
        // Without SHADER_F16 an f16 configuration cannot run.
        assert_eq!(choose(&nv, coop, 32), None);
        // Metal: 8×8 f32 and f16; f16 first, f32 where the device has no SHADER_F16.
        let metal = [
            prop(8, 8, 8, S::F32, S::F32),
            prop(8, 8, 8, S::F16, S::F16),
            prop(8, 8, 8, S::F16, S::F32),
        ];
        assert_eq!(
            choose(&metal, coop | f16, 32).unwrap().input,
            CoopInput::F16
        );
        assert_eq!(choose(&metal, coop, 32).unwrap().input, CoopInput::F32);
        // Not without the feature on the device, nor without a subgroup size.
        assert_eq!(choose(&metal, f16, 32), None);
        assert_eq!(choose(&metal, coop | f16, 0), None);
    }

    #[test]
    fn tilings_fit_the_limits_they_were_chosen_for() {
        for v in [8, 16] {
            for input in [CoopInput::F16, CoopInput::F32] {
                for subgroup in [8, 32, 64, 128] {
                    let c = Config {
                        size: v,
                        input,
                        subgroup,
                    };
                    let l = wgpu::Limits::default();
                    let t = tiling(&c, &l).unwrap();
                    assert!(t.workgroup_bytes(&c) <= l.max_compute_workgroup_storage_size);
                    assert!(t.invocations(&c) <= l.max_compute_invocations_per_workgroup);
                    assert_eq!(t.bk % c.size, 0, "BK is a whole number of products");
                    // 16-byte alignment of staged rows (see `tiling`).
                    assert_eq!((t.bk + t.pad) * c.input.bytes() % 16, 0);
                }
            }
        }
        let c = Config {
            size: 16,
            input: CoopInput::F16,
            subgroup: 32,
        };
        let t = tiling(&c, &wgpu::Limits::default()).unwrap();
        assert_eq!((t.bm(&c), t.bn(&c)), (64, 64));
    }
}
