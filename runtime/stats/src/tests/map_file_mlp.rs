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
    for (mutate, want) in cases {
        let mut v = good.clone();
        mutate(&mut v);
        let p = write(&dir, &v);
        let e = AnyUndoMap::load(&p).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("bad.json") && !e.contains('\n'), "want `{want}`, got: {e}");
    }
    let p = write(&dir, &json!([1, 2]));
    assert!(AnyUndoMap::load(&p).unwrap_err().to_string().contains("not a JSON object"));
}

#[test]
fn any_map_loads_a_linear_map_and_lifts_it() {
    let dir = TempDir::new("mlp-any-linear");
    let mut eq = crate::fit::Equations::new(1, 2, false);
    eq.push_job(&[1.0, 3.0], &[1.0, 0.0, 2.0, 1.0]).unwrap();
    let fit = crate::fit::fit_lin(&eq, &crate::fit::LinFitOptions::default()).unwrap();
    let map = crate::map_file::UndoMap::from_fit("rotated-swimmer", "swimmer", &fit, 4, json!({}));
    let p = dir.path().join("lin.json");
    map.save(&p).unwrap();
    let any = AnyUndoMap::load(&p).unwrap();
    assert_eq!(any.kind(), "linear");
    let y = any.lift(&[1.0, 1.0]).unwrap();
    let want = crate::fit::lift(&map.a_row_major(), None, &[1.0, 1.0]).unwrap();
    assert!((y[0] - want[0]).abs() < 1e-12);
    assert!(MlpUndoMap::load(&p).unwrap_err().to_string().contains("expected `mlp`"));
}
