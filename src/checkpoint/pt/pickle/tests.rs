use super::super::read_pt_bytes;
use super::super::tests::{err, f32s, zip_pt, P};

#[test]
fn refuses_posix_system() {
    let mut p = P::new();
    p.global("posix", "system")
        .str("touch /tmp/tacfilm-pwned")
        .op(0x85)
        .op(b'R');
    let e = err(&zip_pt(&p.stop(), &[]));
    assert!(
        e.contains("refusing to unpickle global `posix.system`"),
        "{e}"
    );
}

#[test]
fn refuses_other_globals() {
    for (m, n) in [
        ("builtins", "eval"),
        ("__builtin__", "getattr"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("torch", "load"),
    ] {
        let mut p = P::new();
        p.global(m, n);
        let e = err(&zip_pt(&p.stop(), &[]));
        assert!(e.contains(&format!("`{m}.{n}`")), "{e}");
    }
}

#[test]
fn refuses_builtins_eval_via_stack_global() {
    let mut p = P::new();
    p.0[1] = 4;
    p.stack_global("builtins", "eval")
        .op(0x94)
        .short_str("1+1")
        .op(0x85)
        .op(b'R');
    let e = err(&zip_pt(&p.stop(), &[]));
    assert!(
        e.contains("refusing to unpickle global `builtins.eval`"),
        "{e}"
    );
}

#[test]
fn refuses_unsupported_opcodes() {
    let mut p = P::new();
    p.global("collections", "OrderedDict").op(b')').op(0x81); // NEWOBJ
    let e = err(&zip_pt(&p.stop(), &[]));
    assert!(
        e.ends_with("unsupported pickle opcode 0x81 (NEWOBJ)"),
        "{e}"
    );
    let e = err(&zip_pt(&[0x80, 2, 0xf0, b'.'], &[]));
    assert!(e.contains("unknown pickle opcode 0xf0"), "{e}");
    // Calling a storage class is not something torch.save writes.
    let mut p = P::new();
    p.global("torch", "FloatStorage").op(b')').op(b'R');
    let e = err(&zip_pt(&p.stop(), &[]));
    assert!(e.contains("refusing to call torch.FloatStorage"), "{e}");
}

#[test]
fn protocol4_parameters_memo_and_metadata() {
    // What torch.save(module.state_dict(), pickle_protocol=4) writes for a Parameter,
    // including the `_metadata` BUILD and a tensor shared through the memo.
    let mut p = P::new();
    p.0[1] = 4;
    p.op(0x95).raw(&0u64.to_le_bytes());
    p.stack_global("collections", "OrderedDict")
        .op(0x94)
        .op(b')')
        .op(b'R')
        .op(0x94)
        .op(b'(');
    p.short_str("module.w").op(0x94);
    p.stack_global("torch._utils", "_rebuild_parameter")
        .op(0x94);
    p.tensor("FloatStorage", "0", 2, 0, &[2], &[1]).op(0x94);
    p.op(0x88)
        .ordered_dict()
        .op(0x87)
        .op(b'R')
        .op(b'r')
        .raw(&100u32.to_le_bytes());
    p.short_str("tied").op(b'j').raw(&100u32.to_le_bytes());
    p.op(b'u');
    p.op(b'}')
        .short_str("_metadata")
        .ordered_dict()
        .short_str("")
        .op(b'}')
        .short_str("version")
        .op(b'K')
        .op(1);
    p.op(b's').op(b's').op(b's').op(b'b');
    let file = zip_pt(&p.stop(), &[("0", f32s(&[3.0, 4.0]))]);
    let m = read_pt_bytes(&file, "head.pt").unwrap();
    assert_eq!(m.keys().collect::<Vec<_>>(), ["module.w", "tied"]);
    assert_eq!(m["module.w"].to_f32(), [3.0, 4.0]);
    assert_eq!(m["tied"], m["module.w"]);
}

#[test]
fn released_files_skip_opaque_objects_and_still_refuse_code() {
    use super::super::read_released_bytes;
    // {"model": {"w": tensor}, "sched": <tactile_ssl scheduler built by NEWOBJ + BUILD>,
    //  "opt": functools.partial(torch.optim.adamw.AdamW)(...), "dd": defaultdict(dict)}
    let mut p = P::new();
    p.op(b'}').op(b'(');
    p.short_str("model").op(b'}').short_str("w");
    p.tensor("FloatStorage", "0", 2, 0, &[2], &[1]);
    p.op(b's');
    p.short_str("sched")
        .global(
            "tactile_ssl.model.custom_scheduler",
            "WarmupCosineScheduler",
        )
        .op(b')')
        .op(0x81)
        .op(b'}')
        .short_str("T_max")
        .int(100)
        .op(b's')
        .op(b'b');
    p.short_str("opt")
        .global("functools", "partial")
        .global("torch.optim.adamw", "AdamW")
        .op(0x85)
        .op(b'R');
    p.short_str("dd")
        .global("collections", "defaultdict")
        .global("builtins", "dict")
        .op(0x85)
        .op(b'R');
    p.op(b'u');
    let file = zip_pt(&p.stop(), &[("0", f32s(&[1.0, 2.0]))]);
    let (m, opaque) = read_released_bytes(&file, "x.ckpt", &|_| true).unwrap();
    assert_eq!(m.keys().collect::<Vec<_>>(), ["model.w"]);
    assert_eq!(m["model.w"].to_f32(), [1.0, 2.0]);
    assert_eq!(
        opaque,
        [
            "builtins.dict",
            "functools.partial",
            "tactile_ssl.model.custom_scheduler.WarmupCosineScheduler",
            "torch.optim.adamw.AdamW"
        ]
    );
    // The plain reader still refuses the first of them.
    let e = err(&file);
    assert!(
        e.contains("refusing to unpickle global `tactile_ssl.model"),
        "{e}"
    );
    // And the released reader refuses code, wherever it sits.
    for (m, n) in [
        ("posix", "system"),
        ("builtins", "eval"),
        ("builtins", "getattr"),
        ("tactile_ssl.utils", "run_shell"),
    ] {
        let mut p = P::new();
        p.op(b'}')
            .short_str("x")
            .global("functools", "partial")
            .global(m, n)
            .op(0x85)
            .op(b'R')
            .op(b's');
        let e = read_released_bytes(&zip_pt(&p.stop(), &[]), "x.ckpt", &|_| true)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains(&format!("refusing to unpickle global `{m}.{n}`")),
            "{e}"
        );
        assert!(!e.contains('\n'), "{e}");
    }
}

#[test]
fn value_floods_are_refused() {
    let mut p = P::new();
    p.raw(&vec![b'N'; 1 << 24]);
    let e = err(&zip_pt(&p.stop(), &[]));
    assert!(e.contains("values"), "{e}");
}
