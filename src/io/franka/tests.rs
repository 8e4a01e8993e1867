use super::*;

#[test]
fn parses_urls() {
    let u = FrankaUrl::parse("franka://10.0.0.2").unwrap();
    assert_eq!(
        u,
        FrankaUrl {
            address: "10.0.0.2".into(),
            fci: None
        }
    );
    assert_eq!(
        FrankaUrl::parse("franka://fr3.local?fci=10").unwrap().fci,
        Some(FciVersion::V10)
    );
    assert_eq!(
        FrankaUrl::parse("franka://panda/?fci=5").unwrap().fci,
        Some(FciVersion::V5)
    );
    assert_eq!(
        FrankaUrl::parse("franka://127.0.0.1:1400").unwrap().address,
        "127.0.0.1:1400"
    );
    for bad in [
        "10.0.0.2",
        "franka://",
        "franka://a/b",
        "franka://x?fci=7",
        "franka://x?speed=1",
    ] {
        let e = FrankaUrl::parse(bad).unwrap_err().to_string();
        assert!(e.starts_with(bad) && !e.contains('\n'), "{e}");
    }
}

#[test]
fn errors_are_one_line_without_prefixes() {
    assert_eq!(
        one_line("libfranka: Motion aborted by reflex!\n  [cartesian_reflex]\n"),
        "Motion aborted by reflex!; [cartesian_reflex]"
    );
    let e = FrankaError::Network(
        "libfranka: Connection to FCI refused. Please install FCI feature or enable FCI mode in Desk.".into(),
    );
    assert_eq!(
        connect_error(&e, None),
        "cannot connect (connection refused; is FCI enabled in Desk?)"
    );
    let e = FrankaError::IncompatibleVersion {
        server_version: 5,
        library_version: 10,
    };
    assert!(connect_error(&e, Some(FciVersion::V10)).contains("?fci=5"));
}
