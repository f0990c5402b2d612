use super::util::{Rng, TempDir};
use crate::fit::{fit_lin, Equations, LinFitOptions};
use crate::map_file::{format_rfc3339, MapFileError, UndoMap};
use serde_json::{json, Value};

/// A real fitted map: affine, d_s = 2, d_t = 3.
fn sample_map() -> UndoMap {
    let mut rng = Rng::new(30);
    let mut eq = Equations::new(2, 3, true);
    eq.push_job(&rng.sym_vec(8 * 2), &rng.sym_vec(8 * 3))
        .unwrap();
    let fit = fit_lin(
        &eq,
        &LinFitOptions {
            affine: true,
            ..LinFitOptions::default()
        },
    )
    .unwrap();
    UndoMap::from_fit(
        "rotated-swimmer",
        "Swimmer-v5",
        &fit,
        5000,
        json!({ "seed": 7, "horizon": 8 }),
    )
}

/// A linear map with d_s = 17, d_t = 17, built by hand.
fn square_map(d: usize) -> UndoMap {
    let mut map = sample_map();
    map.d_s = d;
    map.d_t = d;
    map.affine = false;
    map.b = None;
    map.a = (0..d)
        .map(|i| (0..d).map(|j| f64::from(u8::from(i == j))).collect())
        .collect();
    map.diagnostics.unknowns_per_row = d;
    map
}

fn write_json(dir: &TempDir, name: &str, value: &Value) -> std::path::PathBuf {
    let path = dir.path().join(name);
    std::fs::write(&path, serde_json::to_vec_pretty(value).unwrap()).unwrap();
    path
}

fn load_err(path: &std::path::Path) -> String {
    UndoMap::load(path).unwrap_err().to_string()
}

#[test]
fn round_trip() {
    let dir = TempDir::new("roundtrip");
    let map = sample_map();
    assert_eq!(
        (map.format.as_str(), map.version, map.kind.as_str()),
        ("lumos-undo-map", 1, "linear")
    );
    assert_eq!(map.a.len(), 2);
    assert!(map.affine && map.b.as_ref().unwrap().len() == 2);
    let path = dir.path().join("map.json");
    map.save(&path).unwrap();
    let back = UndoMap::load(&path).unwrap();
    assert_eq!(back, map);
    // load's field-by-field decoder and the plain serde derive agree.
    let via_serde: UndoMap = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(via_serde, map);
    assert_eq!(back.a_row_major(), map.a.concat());

    // Rank-deficient diagnostics (infinite condition number) survive too.
    let mut map = sample_map();
    map.diagnostics.condition_number = f64::INFINITY;
    map.save(&path).unwrap();
    assert_eq!(
        UndoMap::load(&path).unwrap().diagnostics.condition_number,
        f64::INFINITY
    );
}

#[test]
fn truncated_file_is_a_parse_error() {
    let dir = TempDir::new("truncated");
    let path = dir.path().join("map.json");
    sample_map().save(&path).unwrap();
    let full = std::fs::read(&path).unwrap();
    std::fs::write(&path, &full[..full.len() / 2]).unwrap();
    let err = UndoMap::load(&path).unwrap_err();
    assert!(matches!(err, MapFileError::Parse { .. }));
    let msg = err.to_string();
    assert!(
        msg.starts_with(&format!(
            "undo map {}: invalid JSON: EOF while parsing",
            path.display()
        )),
        "{msg}"
    );
    assert!(!msg.contains('\n'));

    std::fs::write(&path, b"").unwrap();
    assert!(load_err(&path).contains("invalid JSON"));
    std::fs::write(&path, b"[1, 2]").unwrap();
    assert_eq!(
        load_err(&path),
        format!(
            "undo map {}: field `(top level)` is not a JSON object",
            path.display()
        )
    );
}

#[test]
fn unknown_field_is_rejected() {
    let dir = TempDir::new("unknown");
    let mut value = serde_json::to_value(sample_map()).unwrap();
    value["colour"] = json!("blue");
    let path = write_json(&dir, "map.json", &value);
    let msg = load_err(&path);
    assert!(
        msg.starts_with(&format!(
            "undo map {}: field `colour` is not a known field",
            path.display()
        )),
        "{msg}"
    );
    assert!(
        serde_json::from_value::<UndoMap>(value).is_err(),
        "serde derive denies unknown fields too"
    );

    let mut value = serde_json::to_value(sample_map()).unwrap();
    value["diagnostics"]["colour"] = json!(1);
    let msg = load_err(&write_json(&dir, "nested.json", &value));
    assert!(
        msg.contains("field `diagnostics` is invalid: unknown field `colour`"),
        "{msg}"
    );
}

#[test]
fn wrong_shapes_and_values_name_the_field() {
    let dir = TempDir::new("shape");
    let base = serde_json::to_value(square_map(17)).unwrap();
    let check = |name: &str, edit: &dyn Fn(&mut Value), expected: &str| {
        let mut value = base.clone();
        edit(&mut value);
        let path = write_json(&dir, name, &value);
        assert_eq!(
            load_err(&path),
            format!("undo map {}: {expected}", path.display())
        );
    };
    check(
        "rows.json",
        &|v| {
            v["a"].as_array_mut().unwrap().pop();
        },
        "field `a` has 16 rows, expected d_s = 17",
    );
    check(
        "cols.json",
        &|v| {
            v["a"][3].as_array_mut().unwrap().push(json!(0.5));
        },
        "field `a` row 3 has 18 entries, expected d_t = 17",
    );
    check(
        "format.json",
        &|v| v["format"] = json!("other"),
        "field `format` is `other`, expected `lumos-undo-map`",
    );
    check(
        "version.json",
        &|v| v["version"] = json!(2),
        "field `version` is 2, expected 1",
    );
    check(
        "kind.json",
        &|v| v["kind"] = json!("mlp"),
        "field `kind` is `mlp`, expected `linear`",
    );
    check(
        "nob.json",
        &|v| v["affine"] = json!(true),
        "field `b` is missing, expected d_s = 17 entries since `affine` is true",
    );
    check(
        "b.json",
        &|v| v["b"] = json!([1.0]),
        "field `b` is present but `affine` is false",
    );
    check(
        "missing.json",
        &|v| {
            v.as_object_mut().unwrap().remove("d_t");
        },
        "field `d_t` is missing",
    );
    check(
        "unknowns.json",
        &|v| v["diagnostics"]["unknowns_per_row"] = json!(18),
        "field `diagnostics.unknowns_per_row` is 18, expected d_t + affine = 17",
    );
    let mut value = base.clone();
    value["d_s"] = json!("seventeen");
    let msg = load_err(&write_json(&dir, "type.json", &value));
    assert!(
        msg.contains("field `d_s` is invalid: invalid type: string \"seventeen\""),
        "{msg}"
    );

    let missing = dir.path().join("absent.json");
    let err = UndoMap::load(&missing).unwrap_err();
    assert!(matches!(err, MapFileError::Read { .. }));
    assert!(err
        .to_string()
        .starts_with(&format!("undo map {}: cannot read: ", missing.display())));
}

#[test]
fn atomic_save_leaves_no_temporary_files() {
    let dir = TempDir::new("atomic");
    let path = dir.path().join("map.json");
    let mut map = sample_map();
    map.save(&path).unwrap();
    map.target_samples = 10_000;
    map.save(&path).unwrap();
    assert_eq!(dir.entries(), vec!["map.json".to_string()]);
    assert_eq!(UndoMap::load(&path).unwrap().target_samples, 10_000);

    // Rename onto a non-empty directory fails: error, temporary removed, nothing else moved.
    let blocked = dir.path().join("blocked");
    std::fs::create_dir(&blocked).unwrap();
    std::fs::write(blocked.join("keep"), b"x").unwrap();
    let err = map.save(&blocked).unwrap_err();
    assert!(matches!(err, MapFileError::Write { .. }), "{err}");
    assert_eq!(
        dir.entries(),
        vec!["blocked".to_string(), "map.json".to_string()]
    );

    // An invalid map is refused before anything is written.
    let mut bad = sample_map();
    bad.a.pop();
    let other = dir.path().join("other.json");
    let msg = bad.save(&other).unwrap_err().to_string();
    assert_eq!(
        msg,
        format!(
            "undo map {}: field `a` has 1 rows, expected d_s = 2",
            other.display()
        )
    );
    assert_eq!(
        dir.entries(),
        vec!["blocked".to_string(), "map.json".to_string()]
    );

    let mut nan = sample_map();
    nan.a[1][2] = f64::NAN;
    assert_eq!(
        nan.validate().unwrap_err().to_string(),
        "undo map (in memory): field `a` row 1 entry 2 is not finite"
    );
}

#[test]
fn compatibility_check() {
    let map = sample_map();
    map.check_compatible("rotated-swimmer", 3, 2).unwrap();
    assert_eq!(
        map.check_compatible("fusion-swimmer", 3, 2).unwrap_err().to_string(),
        "undo map for task `rotated-swimmer`: field `task` is `rotated-swimmer`, expected `fusion-swimmer`"
    );
    assert_eq!(
        map.check_compatible("rotated-swimmer", 30, 2)
            .unwrap_err()
            .to_string(),
        "undo map for task `rotated-swimmer`: field `d_t` is 3, expected 30"
    );
    assert!(matches!(
        map.check_compatible("rotated-swimmer", 3, 8),
        Err(MapFileError::Incompatible { field: "d_s", .. })
    ));
}

#[test]
fn created_timestamps() {
    assert_eq!(format_rfc3339(0), "1970-01-01T00:00:00Z");
    assert_eq!(format_rfc3339(951_782_400), "2000-02-29T00:00:00Z");
    assert_eq!(format_rfc3339(1_700_000_000), "2023-11-14T22:13:20Z");
    let created = sample_map().created;
    assert_eq!(
        (created.len(), &created[10..11], &created[19..]),
        (20, "T", "Z")
    );
}
