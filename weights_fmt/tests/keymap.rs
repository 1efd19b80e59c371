//! KeyMap: prefix detection, prefixed lookups, unused-key reporting.

use std::collections::BTreeMap;

use edgelpr_weights::{
    serialize_safetensors, Dtype, KeyMap, OwnedTensor, WeightErrorKind, WeightFile,
};

fn file(keys: &[&str]) -> WeightFile {
    let tensors: Vec<OwnedTensor> = keys
        .iter()
        .map(|k| {
            if k.ends_with("num_batches_tracked") {
                OwnedTensor::new(*k, Dtype::I64, vec![], 0i64.to_le_bytes().to_vec())
            } else {
                OwnedTensor::from_f32(*k, vec![2], &[1.0, 2.0])
            }
        })
        .collect();
    WeightFile::from_bytes(
        "km.safetensors",
        serialize_safetensors(&tensors, &BTreeMap::new()).unwrap(),
    )
    .unwrap()
}

#[test]
fn module_prefix_is_stripped() {
    let wf = file(&[
        "module.conv1.weight",
        "module.bn1.weight",
        "module.bn1.num_batches_tracked",
        "module.fc.weight",
    ]);
    let km = KeyMap::new(&wf);
    assert_eq!(km.prefix(), "module.");
    assert!(km.contains("conv1.weight"));
    assert!(!km.contains("module.conv1.weight"));
    assert_eq!(km.shape("fc.weight"), Some(&[2][..]));
    assert_eq!(km.get("bn1.weight").unwrap().name, "module.bn1.weight");
    assert_eq!(km.f32_tensor("fc.weight", &[2]).unwrap(), vec![1.0, 2.0]);
    let e = km.f32_tensor("conv1.weight", &[3]).unwrap_err();
    assert!(matches!(e.kind, WeightErrorKind::ShapeMismatch { .. }));
    assert_eq!(e.tensor.as_deref(), Some("module.conv1.weight"));
    assert!(e.to_string().contains("\"module.conv1.weight\""));
    let e = km.f32_tensor("nope", &[2]).unwrap_err();
    assert_eq!(e.tensor.as_deref(), Some("module.nope"));
    assert!(std::ptr::eq(km.file(), &wf));
}

#[test]
fn repeated_prefixes_are_stripped() {
    let wf = file(&["module.backbone.a.weight", "module.backbone.b.weight"]);
    assert_eq!(KeyMap::new(&wf).prefix(), "module.backbone.");
    let wf = file(&["model.model.x", "model.model.y"]);
    assert_eq!(KeyMap::new(&wf).prefix(), "model.model.");
}

#[test]
fn mixed_prefixes_are_not_stripped() {
    let wf = file(&["module.conv1.weight", "fc.weight"]);
    let km = KeyMap::new(&wf);
    assert_eq!(km.prefix(), "");
    assert!(km.contains("module.conv1.weight"));
    let wf = file(&["module.a", "backbone.b"]);
    assert_eq!(KeyMap::new(&wf).prefix(), "");
    // A key that is only the prefix would become empty: not stripped.
    let wf = file(&["module.", "module.a"]);
    assert_eq!(KeyMap::new(&wf).prefix(), "");
    let wf = file(&["modules.a", "modules.b"]);
    assert_eq!(KeyMap::new(&wf).prefix(), "");
    let wf = file(&[]);
    assert_eq!(KeyMap::new(&wf).prefix(), "");
}

#[test]
fn unused_lists_never_used_keys() {
    let wf = file(&[
        "module.conv1.weight",
        "module.bn1.weight",
        "module.bn1.num_batches_tracked",
        "module.layer1.0.conv1.weight",
        "module.fc.weight",
    ]);
    let km = KeyMap::new(&wf);
    assert_eq!(
        km.unused(),
        [
            "bn1.weight",
            "conv1.weight",
            "fc.weight",
            "layer1.0.conv1.weight"
        ]
    );
    km.mark_used("conv1.weight");
    km.f32_tensor("fc.weight", &[2]).unwrap(); // marks used on success
    let _ = km.f32_tensor("bn1.weight", &[7]); // failure: not marked
    assert_eq!(km.unused(), ["bn1.weight", "layer1.0.conv1.weight"]);
    km.mark_used("bn1.weight");
    km.mark_used("layer1.0.conv1.weight");
    assert!(km.unused().is_empty());
}

#[test]
fn keymap_is_sync() {
    fn f<T: Sync + Send>() {}
    f::<KeyMap<'static>>();
}
