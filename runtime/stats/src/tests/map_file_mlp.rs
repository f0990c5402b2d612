//! `kind = "mlp"` map files: round trip, native evaluation, validation errors naming the
//! field, and loading either kind through `AnyUndoMap`.

use super::util::TempDir;
use crate::map_file::{AnyUndoMap, MlpLayer, MlpTraining, MlpUndoMap, Normalisation, Undo};
use serde_json::{json, Value};

fn tiny() -> MlpUndoMap {
    // d_t = 2 -> 3 hidden (relu) -> d_s = 1, with both normalisations.
    MlpUndoMap::new(
        "polar-halfcheetah",
        "halfcheetah",
        "relu",
        Some(Normalisation { mean: vec![1.0, -1.0], std: vec![2.0, 0.5] }),
        Some(Normalisation { mean: vec![10.0], std: vec![3.0] }),
        vec![
            MlpLayer { w: vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, -1.0]], b: vec![0.0, 0.5, -0.25] },
            MlpLayer { w: vec![vec![1.0, 2.0, -1.0]], b: vec![0.125] },
        ],
        MlpTraining { epochs: 3.0, steps: 3, sequences: 2, final_loss: 0.5, lr: 1e-3, weight_decay: 1e-4 },
        120,
        json!({"seed": 1}),
    )
}

#[test]
fn round_trip_and_native_lift() {
    let dir = TempDir::new("mlp-roundtrip");
    let path = dir.path().join("m.json");
    let m = tiny();
    assert_eq!((m.d_t, m.d_s, m.hidden()), (2, 1, vec![3]));
    m.save(&path).unwrap();
    let any = AnyUndoMap::load(&path).unwrap();
    assert_eq!(any, AnyUndoMap::Mlp(m.clone()));
    assert_eq!(MlpUndoMap::load(&path).unwrap(), m);
    // x = (3, 0): h0 = ((3-1)/2, (0+1)/0.5) = (1, 2); h1 = relu(1, 2.5, -1.25) = (1, 2.5, 0);
    // z = 1 + 5 - 0 + 0.125 = 6.125; y = 10 + 3 * 6.125 = 28.375.
    let y = any.lift(&[3.0, 0.0]).unwrap();
    assert_eq!(y, vec![28.375]);
    assert_eq!((any.kind(), any.d_t(), any.d_s(), any.target_samples()), ("mlp", 2, 1, 120));
    assert!(any.check_compatible("polar-halfcheetah", 2, 1).is_ok());
    assert!(any.check_compatible("polar-ant", 2, 1).unwrap_err().to_string().contains("task"));
}

fn write(dir: &TempDir, v: &Value) -> std::path::PathBuf {
    let p = dir.path().join("bad.json");
    std::fs::write(&p, serde_json::to_vec(v).unwrap()).unwrap();
    p
}

#[test]
fn invalid_mlp_maps_name_the_field() {
    let dir = TempDir::new("mlp-invalid");
    let good = serde_json::to_value(tiny()).unwrap();
    let cases: Vec<(Box<dyn Fn(&mut Value)>, &str)> = vec![
        (Box::new(|v| v["layers"][0]["w"][1] = json!([1.0])), "layers[0].w` row 1 has 1 entries, expected 2"),
        (Box::new(|v| v["layers"][1]["b"] = json!([1.0, 2.0])), "layers[1].b` has 2 entries, expected 1"),
        (Box::new(|v| v["d_s"] = json!(2)), "expected d_s = 2"),
        (Box::new(|v| v["activation"] = json!("gelu")), "activation` is `gelu`"),
        (Box::new(|v| v["input_norm"]["std"][0] = json!(0.0)), "input_norm.std` entry 0 is 0, expected > 0"),
        (Box::new(|v| v["output_norm"]["mean"] = json!([1.0, 2.0])), "output_norm.mean` has 2 entries, expected 1"),
        (Box::new(|v| v["layers"] = json!([])), "layers` is empty"),
        (Box::new(|v| v["kind"] = json!("spline")), "kind` is `spline`, expected `linear` or `mlp`"),
        (Box::new(|v| { v.as_object_mut().unwrap().remove("kind"); }), "kind` is missing"),
        (Box::new(|v| v["surprise"] = json!(1)), "unknown field `surprise`"),
    ];
    assert_each_mutation_is_named(&dir, &good, cases);
    let p = write(&dir, &json!([1, 2]));
    assert!(AnyUndoMap::load(&p).unwrap_err().to_string().contains("not a JSON object"));
}

/// A fitted linear map, d_t = 2 -> d_s = 1.
fn tiny_linear() -> crate::map_file::UndoMap {
    let mut eq = crate::fit::Equations::new(1, 2, false);
    eq.push_job(&[1.0, 3.0], &[1.0, 0.0, 2.0, 1.0]).unwrap();
    let fit = crate::fit::fit_lin(&eq, &crate::fit::LinFitOptions::default()).unwrap();
    crate::map_file::UndoMap::from_fit("rotated-swimmer", "swimmer", &fit, 4, json!({}))
}

#[test]
fn any_map_loads_a_linear_map_and_lifts_it() {
    let dir = TempDir::new("mlp-any-linear");
    let map = tiny_linear();
    let p = dir.path().join("lin.json");
    map.save(&p).unwrap();
    let any = AnyUndoMap::load(&p).unwrap();
    assert_eq!(any.kind(), "linear");
    let y = any.lift(&[1.0, 1.0]).unwrap();
    let want = crate::fit::lift(&map.a_row_major(), None, &[1.0, 1.0]).unwrap();
    assert!((y[0] - want[0]).abs() < 1e-12);
    assert!(MlpUndoMap::load(&p).unwrap_err().to_string().contains("expected `mlp`"));
}

fn tiny_residual() -> MlpUndoMap {
    use crate::map_file::{MlpExtrapolation, MlpSkip};
    tiny()
        .with_skip(Some(MlpSkip { w: vec![vec![0.5, -1.0]] }))
        .with_extrapolation(Some(MlpExtrapolation { lo: vec![-2.0, -1.0], hi: vec![4.0, 1.0], slope: vec![vec![2.0, -3.0]] }))
}

#[test]
fn skip_and_extrapolation_round_trip_and_lift_as_documented() {
    let dir = TempDir::new("mlp-residual");
    let path = dir.path().join("m.json");
    let m = tiny_residual();
    m.save(&path).unwrap();
    let any = AnyUndoMap::load(&path).unwrap();
    assert_eq!(any, AnyUndoMap::Mlp(m.clone()));
    // Inside the box, x = (3, 0): the plain network gives z = 6.125 from h0 = (1, 2); the
    // skip adds 0.5 * 1 - 1.0 * 2 = -1.5, so z = 4.625 and y = 10 + 3 * 4.625 = 23.875.
    assert_eq!(any.lift(&[3.0, 0.0]).unwrap(), vec![23.875]);
    // x = (6, -3) is clamped to c = (4, -1): h0 = (1.5, 0), h1 = relu(1.5, 0.5, 1.25),
    // z = 1.5 + 1 - 1.25 + 0.125 + 0.75 (skip) = 2.125, y = 10 + 3 * 2.125 = 16.375, and
    // the tail adds 2 * (6 - 4) - 3 * (-3 + 1) = 10.
    assert_eq!(any.lift(&[6.0, -3.0]).unwrap(), vec![26.375]);
}

#[test]
fn map_files_without_skip_or_extrapolation_load_as_before() {
    // A file written before those fields existed: no `skip`, no `extrapolation` key.
    let dir = TempDir::new("mlp-old");
    let mut v = serde_json::to_value(tiny()).unwrap();
    assert!(v.get("skip").is_none() && v.get("extrapolation").is_none(), "absent parts are not written");
    v["metadata"] = json!({"written by": "an older lumos"});
    let p = dir.path().join("old.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    let m = MlpUndoMap::load(&p).unwrap();
    assert!(m.skip.is_none() && m.extrapolation.is_none());
    assert_eq!(AnyUndoMap::load(&p).unwrap().lift(&[3.0, 0.0]).unwrap(), vec![28.375]);
    let again = dir.path().join("again.json");
    m.save(&again).unwrap();
    let back: Value = serde_json::from_slice(&std::fs::read(&again).unwrap()).unwrap();
    assert!(back.get("skip").is_none() && back.get("extrapolation").is_none());
}

#[test]
fn invalid_skip_and_extrapolation_name_the_field() {
    let dir = TempDir::new("mlp-residual-invalid");
    let good = serde_json::to_value(tiny_residual()).unwrap();
    let cases: Vec<(Box<dyn Fn(&mut Value)>, &str)> = vec![
        (Box::new(|v| v["skip"]["w"] = json!([[1.0, 2.0], [3.0, 4.0]])), "skip.w` has 2 rows, expected d_s = 1"),
        (Box::new(|v| v["skip"]["w"] = json!([[1.0]])), "skip.w` row 0 has 1 entries, expected d_t = 2"),
        (Box::new(|v| v["extrapolation"]["lo"] = json!([0.0])), "extrapolation.lo` has 1 entries, expected d_t = 2"),
        (Box::new(|v| v["extrapolation"]["hi"] = json!([-5.0, 1.0])), "extrapolation.hi` entry 0 is -5, below lo = -2"),
        (Box::new(|v| v["extrapolation"]["slope"] = json!([[1.0, 2.0, 3.0]])), "extrapolation.slope` row 0 has 3 entries"),
        (Box::new(|v| v["skip"]["extra"] = json!(1)), "unknown field `extra`"),
    ];
    assert_each_mutation_is_named(&dir, &good, cases);
}

#[test]
fn an_ensemble_map_lifts_to_the_mean_of_its_members() {
    let a = tiny_residual();
    let mut b = tiny_residual();
    b.layers[0].w[1] = vec![-0.5, 2.0];
    b.layers[1].b = vec![-1.0];
    b.skip.as_mut().unwrap().w = vec![vec![0.25, 0.0]];
    b.extrapolation.as_mut().unwrap().slope = vec![vec![0.0, 1.0]];
    // Two hidden layers too: the deeper one becomes block-diagonal.
    let deep = |m: &MlpUndoMap, k: f64| {
        let mut d = m.clone();
        d.layers.insert(1, MlpLayer { w: vec![vec![1.0, -k, 0.5], vec![k, 1.0, -1.0]], b: vec![0.1, -0.2] });
        d.layers[2] = MlpLayer { w: vec![vec![1.0, k]], b: vec![k] };
        d
    };
    for (x, y) in [(a.clone(), b.clone()), (deep(&a, 0.5), deep(&b, -2.0))] {
        let e = MlpUndoMap::ensemble(&[x.clone(), y.clone()]).unwrap();
        assert_eq!(e.hidden(), x.hidden().iter().map(|w| 2 * w).collect::<Vec<_>>());
        for p in [[3.0, 0.0], [6.0, -3.0], [-5.0, 0.25], [0.5, 0.5]] {
            let want = (x.lift(&p).unwrap()[0] + y.lift(&p).unwrap()[0]) / 2.0;
            let got = e.lift(&p).unwrap()[0];
            assert!((got - want).abs() < 1e-12, "{p:?}: {got} vs {want}");
        }
    }
    let mut other = b.clone();
    other.extrapolation.as_mut().unwrap().hi = vec![5.0, 1.0];
    let err = MlpUndoMap::ensemble(&[a.clone(), other]).unwrap_err().to_string();
    assert!(err.contains("member 1 differs from member 0 in its skip or its box"), "{err}");
    assert!(MlpUndoMap::ensemble(&[]).unwrap_err().to_string().contains("no members"));
}

/// Each mutation of the good map file is refused with a one-line error naming the field.
fn assert_each_mutation_is_named(dir: &TempDir, good: &Value, cases: Vec<(Box<dyn Fn(&mut Value)>, &str)>) {
    for (mutate, want) in cases {
        let mut v = good.clone();
        mutate(&mut v);
        let p = write(dir, &v);
        let e = AnyUndoMap::load(&p).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("bad.json") && !e.contains('\n'), "want `{want}`, got: {e}");
    }
}

#[test]
fn a_gz_path_writes_gzip_and_either_kind_loads_back_whatever_the_name() {
    let dir = TempDir::new("map-gzip");
    let m = tiny_residual();
    let plain = dir.path().join("m.json");
    let gz = dir.path().join("m.json.gz");
    m.save(&plain).unwrap();
    m.save(&gz).unwrap();
    let bytes = std::fs::read(&gz).unwrap();
    assert_eq!(&bytes[..2], &[0x1f, 0x8b], "a .gz path is written as gzip");
    assert!(bytes.len() < std::fs::read(&plain).unwrap().len());
    assert_eq!(AnyUndoMap::load(&gz).unwrap(), AnyUndoMap::Mlp(m.clone()));
    // Detection is by content, not name: a gzip map renamed to .json still loads.
    let renamed = dir.path().join("renamed.json");
    std::fs::copy(&gz, &renamed).unwrap();
    assert_eq!(MlpUndoMap::load(&renamed).unwrap(), m);

    let lin = tiny_linear();
    let lin_gz = dir.path().join("lin.json.gz");
    lin.save(&lin_gz).unwrap();
    assert_eq!(crate::map_file::UndoMap::load(&lin_gz).unwrap(), lin);
    assert_eq!(AnyUndoMap::load(&lin_gz).unwrap(), AnyUndoMap::Linear(lin));

    // A truncated gzip file is a one-line error naming the file, not a JSON error.
    std::fs::write(&gz, &bytes[..bytes.len() / 2]).unwrap();
    let err = AnyUndoMap::load(&gz).unwrap_err();
    assert!(matches!(err, crate::map_file::MapFileError::Gzip { .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.starts_with(&format!("undo map {}: gzip data does not decompress", gz.display())), "{msg}");
    assert!(!msg.contains('\n'));
    // Gzip of something that is not a map: the usual JSON error.
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut enc, b"{\"kind\": ").unwrap();
    std::fs::write(&gz, enc.finish().unwrap()).unwrap();
    assert!(AnyUndoMap::load(&gz).unwrap_err().to_string().contains("invalid JSON"));
    // No temporary files are left beside the maps.
    let mut names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    assert_eq!(names, ["lin.json.gz", "m.json", "m.json.gz", "renamed.json"]);
}
