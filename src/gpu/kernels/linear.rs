use super::coop::{coop_supported, linear_coop, Config};
use super::{u32_of, weight_defines};
use crate::gpu::params::{LinearParams, PatchParams};
use crate::gpu::tune::{RegKernel, TiledShape, DIRECT_ROWS, REG_SHAPES, TILED_SHAPES};
use crate::gpu::{grid, GpuOps, GpuTensor, GpuWeight};
use crate::ops::check::{self, Dims};
use crate::ops::Act;
use anyhow::{anyhow, ensure, Result};
use serde::{Deserialize, Serialize};

/// Rows of X up to which the matrix-vector kernel is used (its accumulator array size).
pub const MATVEC_MAX_M: usize = 8;

/// Outputs per thread of the 4×4 tiled kernel along M and N: fixed by the shader's vec4
/// accumulators. The workgroup shape and K step are tuned (`gpu::tune`).
const TILE_TM: u32 = 4;
const TILE_TN: u32 = 4;

/// One `linear` kernel variant with its blocking: what `gpu::verify` checks and disables, what
/// `gpu::tune` times, and what the selection below picks from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum LinearKernel {
    /// `linear_direct.wgsl`: barrier-free, `rows` rows of Y per invocation (CPU adapters).
    Direct { rows: u32 },
    /// `linear_direct_sg.wgsl`: the same with X loads shared across a fixed-size subgroup;
    /// runs where K is a multiple of 4 and the rows fill whole subgroups, `Direct` elsewhere.
    DirectShared { rows: u32 },
    /// `linear_matvec.wgsl`: M ≤ 8 on GPUs.
    Matvec,
    /// `linear.wgsl`: 4×4 outputs per thread, one workgroup-memory stage.
    Tiled(TiledShape),
    /// `linear_reg.wgsl`: 8×8 or 8×4 outputs per thread, vec4 loads, double-buffered tiles,
    /// f16 products where `f16` (SHADER_F16 only).
    Reg(RegKernel),
    /// `linear_coop.wgsl`: cooperative matrices (tensor cores) in the adapter's square
    /// configuration (`kernels::coop`), for M > 8 on adapters that offer one.
    Coop(Config),
}

impl LinearKernel {
    /// The variant's name in `tacfilm info`, the verdict cache and `TACFILM_DISABLE_KERNELS`:
    /// `FAMILY/blocking`, where the family before the first `/` names the shader.
    pub fn name(&self) -> String {
        match *self {
            LinearKernel::Direct { rows } => format!("linear_direct/rows={rows}"),
            LinearKernel::DirectShared { rows } => format!("linear_direct_sg/rows={rows}"),
            LinearKernel::Matvec => "linear_matvec".into(),
            LinearKernel::Tiled(s) => format!("linear_tiled/{}x{}/bk={}", s.wg_x, s.wg_y, s.bk),
            LinearKernel::Reg(r) => format!(
                "linear_reg{}/{}x{}/{}x{}/bk={}",
                if r.f16 { "_f16" } else { "" },
                r.shape.tm,
                r.shape.tn,
                r.shape.wg_x,
                r.shape.wg_y,
                r.shape.bk
            ),
            LinearKernel::Coop(c) => format!("linear_coop/{}", c.name()),
        }
    }

    /// The kernel's WGSL file stem (`gpu::shader`).
    pub fn shader(&self) -> &'static str {
        match self {
            LinearKernel::Direct { .. } => "linear_direct",
            LinearKernel::DirectShared { .. } => "linear_direct_sg",
            LinearKernel::Matvec => "linear_matvec",
            LinearKernel::Tiled(_) => "linear",
            LinearKernel::Reg(_) => "linear_reg",
            LinearKernel::Coop(_) => "linear_coop",
        }
    }

    /// Why this adapter cannot run the variant at all, if it cannot.
    pub fn unsupported(
        &self,
        features: wgpu::Features,
        limits: &wgpu::Limits,
        fixed_subgroup: Option<u32>,
    ) -> Option<String> {
        match *self {
            LinearKernel::DirectShared { rows } => match fixed_subgroup {
                None => Some("needs subgroups of one fixed size".into()),
                Some(sg) if rows < sg || rows % sg != 0 => {
                    Some(format!("{rows} rows do not fill subgroups of {sg}"))
                }
                Some(_) => None,
            },
            LinearKernel::Reg(r) => {
                if r.f16 && !features.contains(wgpu::Features::SHADER_F16) {
                    return Some("needs SHADER_F16".into());
                }
                let bytes = r.workgroup_bytes();
                let max = limits.max_compute_workgroup_storage_size;
                let threads = r.shape.wg_x * r.shape.wg_y;
                if bytes > max {
                    Some(format!(
                        "needs {bytes} B of workgroup memory, the adapter has {max}"
                    ))
                } else if threads > limits.max_compute_invocations_per_workgroup {
                    Some(format!("needs {threads} invocations per workgroup"))
                } else {
                    None
                }
            }
            _ => None,
        }
    }
}

impl RegKernel {
    /// Workgroup memory of the two X and two W slices.
    pub fn workgroup_bytes(&self) -> u32 {
        let s = self.shape;
        let elems = 2 * s.bk * (s.tm * s.wg_y + s.tn * s.wg_x);
        elems * if self.f16 { 2 } else { 4 }
    }
}

/// Rows of Y per invocation of the barrier-free kernels for an M-row product: the tuned rows,
/// no more than M needs, and for the plain kernel at most 16 (it indexes its per-row arrays in
/// a loop, which CPU adapters' compilers only keep in registers up to ~16 rows; the subgroup
/// kernel is unrolled).
fn direct_rows(rows: u32, m: usize, shared: bool) -> u32 {
    let tm = rows.min((m as u32).next_power_of_two());
    if shared {
        tm
    } else {
        tm.min(16)
    }
}

/// Whether `kernel` runs an M×K product as itself (the subgroup kernel needs quad K and whole
/// subgroups of rows; the matrix-vector kernel M ≤ 8; the f16 kernel SHADER_F16).
fn applies(ops: &GpuOps, kernel: LinearKernel, m: usize, k: usize) -> bool {
    match kernel {
        LinearKernel::DirectShared { rows } => ops.fixed_subgroup_size().is_some_and(|sg| {
            let tm = direct_rows(rows, m, true);
            k % 4 == 0 && tm >= sg && tm % sg == 0
        }),
        LinearKernel::Matvec => m <= MATVEC_MAX_M,
        LinearKernel::Coop(c) => m > MATVEC_MAX_M && coop_supported(ops) == Some(c),
        LinearKernel::Reg(_) => kernel
            .unsupported(ops.features(), ops.limits(), ops.fixed_subgroup_size())
            .is_none(),
        _ => true,
    }
}

/// The kernel an M×K product runs: a variant forced by `gpu::verify` where it applies, else
/// the first enabled one of the adapter's order. CPU adapters: the barrier-free kernel at the
/// tuned rows (shared X loads where they apply), its other row blockings, then the GPU
/// kernels. GPUs: matrix-vector for M ≤ 8, cooperative matrices where the adapter offers a
/// square configuration and the tuner timed them faster, the tuned register-tiled kernel, its other blockings, the tuned
/// tiled shape, the other tiled shapes. A variant that failed its first-run check or that
/// `TACFILM_DISABLE_KERNELS` names is skipped.
pub(crate) fn select(ops: &GpuOps, m: usize, k: usize) -> Result<LinearKernel> {
    if let Some(f) = ops.forced_linear() {
        if applies(ops, f, m, k) {
            return Ok(f);
        }
    }
    let t = ops.tuning();
    let direct = ops.linear_direct();
    // Built lazily on every call (this runs per dispatch): no allocation.
    let barrier_free = [
        LinearKernel::DirectShared {
            rows: t.direct_rows,
        },
        LinearKernel::Direct {
            rows: t.direct_rows,
        },
    ]
    .into_iter()
    .chain(DIRECT_ROWS.map(|rows| LinearKernel::Direct { rows }))
    .filter(move |_| direct);
    // Tensor cores first where the adapter has them, the variant passed its check and the
    // tuner timed it faster than the register-tiled choice.
    let coop = (!direct && t.coop)
        .then(|| coop_supported(ops))
        .flatten()
        .map(LinearKernel::Coop);
    // The tuned register-tiled blocking; should it be disabled (failed its check, or named by
    // the user), the other blockings in the same precision, then (after f16 products) in f32,
    // before the slower tiled kernel.
    let reg = t.reg.into_iter().flat_map(|r| {
        std::iter::once(r)
            .chain(
                [r.f16, false]
                    .into_iter()
                    .flat_map(|f16| REG_SHAPES.map(move |shape| RegKernel { shape, f16 })),
            )
            .map(LinearKernel::Reg)
    });
    barrier_free
        .chain([LinearKernel::Matvec])
        .chain(coop)
        .chain(reg)
        .chain([LinearKernel::Tiled(t.tiled)])
        .chain(TILED_SHAPES.map(LinearKernel::Tiled))
        .find(|&c| applies(ops, c, m, k) && ops.kernel_enabled(&c.name()))
        .ok_or_else(|| anyhow!("linear: every kernel variant is disabled on this adapter"))
}

struct Lora<'a> {
    t: &'a GpuTensor,
    b: &'a GpuWeight,
    scale: f32,
}

/// A residual add fused into the epilogue: `y = res + scale ⊙ y`.
struct Residual<'a> {
    res: &'a GpuTensor,
    scale: Option<&'a GpuTensor>,
}

/// The product with its epilogue; the callers have checked the shapes.
fn linear_impl(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    bias: Option<&GpuTensor>,
    act: Act,
    lora: Option<Lora<'_>>,
    residual: Option<Residual<'_>>,
) -> Result<GpuTensor> {
    let (m, k, n_total) = (x.rows, x.cols, w.rows);
    u32_of(m * k, "linear input elements")?;
    u32_of(m * n_total, "linear output elements")?;
    let kernel = select(ops, m, k)?;
    if let LinearKernel::Coop(_) = kernel {
        return linear_coop(
            ops,
            x,
            w,
            bias,
            act,
            lora.as_ref().map(|l| (l.t, l.b, l.scale)),
            residual.as_ref().map(|r| (r.res, r.scale)),
        );
    }
    let y = ops.alloc(m, n_total)?;
    let mut defines = weight_defines(ops, w.dtype);
    defines.push(("LORA", if lora.is_some() { "1" } else { "0" }.into()));
    defines.push((
        "RESIDUAL",
        if residual.is_some() { "1" } else { "0" }.into(),
    ));
    if residual.is_some() {
        // Bindings are numbered densely: the residual pair follows LoRA's when present.
        let first = if lora.is_some() { 7 } else { 5 };
        defines.push(("RES_BINDING", first.to_string()));
        defines.push(("RES_SCALE_BINDING", (first + 1).to_string()));
    }
    let quad_io = if k % 4 == 0 { "1" } else { "0" };
    // Workgroups per output chunk of `rows` columns.
    let groups: Box<dyn Fn(u32) -> [u32; 3]> = match kernel {
        LinearKernel::Direct { rows } => {
            let tm = direct_rows(rows, m, false);
            defines.push(("TM", tm.to_string()));
            defines.push(("QUAD_IO", quad_io.into()));
            // 8×8 invocations of TM×8 outputs each.
            Box::new(move |n| [n.div_ceil(64), (m as u32).div_ceil(8 * tm), 1])
        }
        LinearKernel::DirectShared { rows } => {
            // One workgroup = one subgroup of SG lanes, each TM×8 outputs; X loads shared.
            let tm = direct_rows(rows, m, true);
            let sg = ops.fixed_subgroup_size().unwrap_or(1);
            defines.push(("TM", tm.to_string()));
            defines.push(("QUAD_IO", quad_io.into()));
            defines.push(("SG", sg.to_string()));
            defines.push(("XS", (tm / sg).to_string()));
            Box::new(move |n| [n.div_ceil(8 * sg), (m as u32).div_ceil(tm), 1])
        }
        LinearKernel::Matvec => {
            let sg = ops.has(wgpu::Features::SUBGROUP);
            defines.push(("SUBGROUPS", if sg { "1" } else { "0" }.into()));
            Box::new(|n| grid(n as u64))
        }
        LinearKernel::Tiled(s) => {
            for (name, v) in [("WG_X", s.wg_x), ("WG_Y", s.wg_y), ("BK", s.bk)] {
                defines.push((name, v.to_string()));
            }
            let (bm, bn) = (TILE_TM * s.wg_y, TILE_TN * s.wg_x);
            Box::new(move |n| [n.div_ceil(bn), (m as u32).div_ceil(bm), 1])
        }
        LinearKernel::Reg(r) => {
            let s = r.shape;
            let (bm, bn) = (s.tm * s.wg_y, s.tn * s.wg_x);
            let threads = s.wg_x * s.wg_y;
            // Quads each thread stages per slice, rounded up.
            let xl = (bm * s.bk / 4).div_ceil(threads);
            let wl = (bn * s.bk / 4).div_ceil(threads);
            for (name, v) in [
                ("WG_X", s.wg_x),
                ("WG_Y", s.wg_y),
                ("TM", s.tm),
                ("TN", s.tn),
                ("TMQ", s.tm / 4),
                ("TNQ", s.tn / 4),
                ("BK", s.bk),
                ("XL", xl),
                ("WL", wl),
            ] {
                defines.push((name, v.to_string()));
            }
            defines.push(("QUAD_IO", quad_io.into()));
            defines.push(("F16_MATH", if r.f16 { "1" } else { "0" }.into()));
            Box::new(move |n| [n.div_ceil(bn), (m as u32).div_ceil(bm), 1])
        }
        LinearKernel::Coop(_) => unreachable!("dispatched by linear_coop above"),
    };
    let shader = kernel.shader();
    for chunk in &w.chunks {
        let params = LinearParams {
            m: m as u32,
            n: chunk.rows as u32,
            k: k as u32,
            n_total: n_total as u32,
            n_offset: chunk.row0 as u32,
            act: act.code(),
            has_bias: bias.is_some() as u32,
            lora_rank: lora.as_ref().map_or(0, |l| l.t.cols as u32),
            lora_scale: lora.as_ref().map_or(0.0, |l| l.scale),
            res_has_scale: residual.as_ref().is_some_and(|r| r.scale.is_some()) as u32,
        };
        let mut binds = vec![
            x.read(),
            chunk.read(),
            bias.map_or_else(|| ops.dummy(), |b| b.read()),
            y.write(),
        ];
        if let Some(l) = &lora {
            binds.push(l.t.read());
            binds.push(l.b.chunks[0].read());
        }
        if let Some(r) = &residual {
            binds.push(r.res.read());
            binds.push(r.scale.map_or_else(|| ops.dummy(), |s| s.read()));
        }
        let groups = groups(chunk.rows as u32);
        ops.dispatch(
            shader,
            &defines,
            bytemuck::bytes_of(&params),
            &binds,
            groups,
        )?;
    }
    Ok(y)
}

pub fn linear(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    act: Act,
) -> Result<GpuTensor> {
    check::linear(x.dims(), w.dims(), b.map(Dims::dims))?;
    linear_impl(ops, x, w, b, act, None, None)
}

/// `res + scale ⊙ (x·Wᵀ + b)` with the residual add in the product's epilogue.
pub fn linear_residual(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    res: &GpuTensor,
    scale: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    check::linear_residual(
        x.dims(),
        w.dims(),
        b.map(Dims::dims),
        res.dims(),
        scale.map(Dims::dims),
    )?;
    linear_impl(ops, x, w, b, Act::None, None, Some(Residual { res, scale }))
}

/// LoRA fused into the base product's epilogue: `T = x·Aᵀ` first (a small product), then one
/// pass over W that adds `s·T·Bᵀ` per output.
pub fn lora_linear(
    ops: &GpuOps,
    x: &GpuTensor,
    w: &GpuWeight,
    b: Option<&GpuTensor>,
    a: &GpuWeight,
    bm: &GpuWeight,
    scale: f32,
) -> Result<GpuTensor> {
    check::lora(x.dims(), w.dims(), b.map(Dims::dims), a.dims(), bm.dims())?;
    let r = a.rows;
    ensure!(r > 0, "lora_linear: rank 0");
    let t = linear_impl(ops, x, a, None, Act::None, None, None)?;
    // The fused epilogue reads B in W's dtype, at rank ≤ 64, from one binding. Otherwise
    // (training's f32 factors over a bf16 base, a larger rank): the base product, then
    // `y + s·(t·Bᵀ)` as a residual with the scale broadcast per channel.
    if bm.dtype != w.dtype || r > 64 || bm.chunks.len() != 1 {
        let y = linear_impl(ops, x, w, b, Act::None, None, None)?;
        let u = linear_impl(ops, &t, bm, None, Act::None, None, None)?;
        let s = crate::ops::Ops::upload(ops, &vec![scale; bm.rows], 1, bm.rows)?;
        return super::pointwise::residual(ops, &y, &u, Some(&s));
    }
    linear_impl(
        ops,
        x,
        w,
        b,
        Act::None,
        Some(Lora {
            t: &t,
            b: bm,
            scale,
        }),
        None,
    )
}

/// Patch gather (`patch_embed.wgsl`) followed by `linear` with the bias.
pub fn patch_embed(
    ops: &GpuOps,
    img: &GpuTensor,
    height: usize,
    width: usize,
    patch: usize,
    w: &GpuWeight,
    b: &GpuTensor,
) -> Result<GpuTensor> {
    check::patch_embed(img.dims(), height, width, patch, w.dims(), b.dims())?;
    let cols = patch_columns(ops, img, height, width, patch)?;
    linear(ops, &cols, w, Some(b), Act::None)
}

/// The image's patches as rows `[N, C·p·p]` (`patch_embed.wgsl`): the forward multiplies them
/// by W, the backward's dW is dyᵀ times them. Shapes are checked by the caller.
pub(crate) fn patch_columns(
    ops: &GpuOps,
    img: &GpuTensor,
    height: usize,
    width: usize,
    patch: usize,
) -> Result<GpuTensor> {
    let c = img.rows;
    let row_len = c * patch * patch;
    let (gh, gw) = (height / patch, width / patch);
    let cols = ops.alloc(gh * gw, row_len)?;
    let total = gh * gw * row_len;
    let params = PatchParams {
        channels: c as u32,
        height: height as u32,
        width: width as u32,
        patch_size: patch as u32,
        grid_w: gw as u32,
        row_len: row_len as u32,
        total: u32_of(total, "patch_embed elements")?,
    };
    ops.dispatch(
        "patch_embed",
        &[],
        bytemuck::bytes_of(&params),
        &[img.read(), cols.write()],
        grid(total.div_ceil(256) as u64),
    )?;
    Ok(cols)
}
