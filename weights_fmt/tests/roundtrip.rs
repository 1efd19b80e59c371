//! Writer -> reader round trips for every dtype.

mod common;

use std::collections::BTreeMap;

use edgelpr_weights::{
    serialize_safetensors, write_safetensors, Dtype, OwnedTensor, WeightErrorKind, WeightFile,
};

fn pattern(n: usize, seed: u8) -> Vec<u8> {
    (0..n)
        .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
        .collect()
}

#[test]
fn every_dtype_round_trips_in_memory_and_on_disk() {
    let mut tensors = Vec::new();
    for (i, d) in Dtype::ALL.into_iter().enumerate() {
        let shape = vec![2, 3];
        let mut data = pattern(6 * d.size(), i as u8);
        if d == Dtype::Bool {
            data.iter_mut().for_each(|b| *b &= 1);
        }
        tensors.push(OwnedTensor::new(format!("t.{}", d.name()), d, shape, data));
    }
    tensors.push(OwnedTensor::new("empty", Dtype::F32, vec![4, 0, 2], vec![]));
    tensors.push(OwnedTensor::from_f32("scalar", vec![], &[1.5]));
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_string(), "resnet".to_string());
    meta.insert("note".to_string(), "quote \" backslash \\ é 😀".to_string());

    let bytes = serialize_safetensors(&tensors, &meta).unwrap();
    let path = common::temp_path("roundtrip");
    write_safetensors(&path, &tensors, &meta).unwrap();
    let from_disk = WeightFile::open(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    let from_mem = WeightFile::from_bytes("mem", bytes).unwrap();

    for wf in [&from_mem, &from_disk] {
        assert_eq!(wf.len(), tensors.len());
        assert_eq!(wf.metadata(), &meta);
        for t in &tensors {
            let v = wf.tensor(&t.name).unwrap();
            assert_eq!(
                (v.dtype, v.shape, v.data),
                (t.dtype, &t.shape[..], &t.data[..])
            );
            assert_eq!(v.numel(), t.shape.iter().product::<usize>());
        }
        assert_eq!(wf.f32_tensor("scalar", &[]).unwrap(), vec![1.5]);
        assert_eq!(
            wf.f32_tensor("empty", &[4, 0, 2]).unwrap(),
            Vec::<f32>::new()
        );
    }
    assert_eq!(from_disk.name(), path.display().to_string());
}

#[test]
fn half_precision_converts_to_f32() {
    let vals = [0.0f32, -1.0, 0.5, 65504.0, 1e-3, -2.75];
    let f16: Vec<u8> = vals
        .iter()
        .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
        .collect();
    let bf16: Vec<u8> = vals
        .iter()
        .flat_map(|&v| half::bf16::from_f32(v).to_le_bytes())
        .collect();
    let f64b: Vec<u8> = vals
        .iter()
        .flat_map(|&v| f64::from(v).to_le_bytes())
        .collect();
    let tensors = [
        OwnedTensor::new("h", Dtype::F16, vec![2, 3], f16),
        OwnedTensor::new("b", Dtype::BF16, vec![6], bf16),
        OwnedTensor::new("d", Dtype::F64, vec![3, 2], f64b),
        OwnedTensor::from_f32("f", vec![6], &vals),
    ];
    let wf = WeightFile::from_bytes(
        "half",
        serialize_safetensors(&tensors, &BTreeMap::new()).unwrap(),
    )
    .unwrap();
    let h: Vec<f32> = vals
        .iter()
        .map(|&v| half::f16::from_f32(v).to_f32())
        .collect();
    let b: Vec<f32> = vals
        .iter()
        .map(|&v| half::bf16::from_f32(v).to_f32())
        .collect();
    assert_eq!(wf.tensor("h").unwrap().to_f32_vec().unwrap(), h);
    assert_eq!(wf.f32_tensor("h", &[2, 3]).unwrap(), h);
    assert_eq!(wf.f32_tensor("b", &[6]).unwrap(), b);
    assert_eq!(wf.f32_tensor("d", &[3, 2]).unwrap(), vals);
    assert_eq!(wf.f32_tensor("f", &[6]).unwrap(), vals);
    assert!(wf.metadata().is_empty());
    wf.check_finite().unwrap();
}

#[test]
fn writer_rejects_inconsistent_tensors() {
    let m = BTreeMap::new();
    let bad_len = [OwnedTensor::from_f32("x", vec![3], &[1.0, 2.0])];
    let e = serialize_safetensors(&bad_len, &m).unwrap_err();
    assert_eq!(
        e.kind,
        WeightErrorKind::LengthMismatch {
            expected: 12,
            found: 8
        }
    );
    assert_eq!(e.tensor.as_deref(), Some("x"));
    let dup = [
        OwnedTensor::from_f32("x", vec![1], &[1.0]),
        OwnedTensor::from_f32("x", vec![1], &[2.0]),
    ];
    assert!(matches!(
        serialize_safetensors(&dup, &m).unwrap_err().kind,
        WeightErrorKind::BadEntry { .. }
    ));
    let reserved = [OwnedTensor::from_f32("__metadata__", vec![1], &[1.0])];
    assert!(serialize_safetensors(&reserved, &m).is_err());
    let e = write_safetensors("/nonexistent-dir/x.safetensors", &[], &m).unwrap_err();
    assert!(matches!(e.kind, WeightErrorKind::Io { .. }), "{e:?}");
    assert!(e
        .to_string()
        .starts_with("/nonexistent-dir/x.safetensors: "));
}

#[test]
fn empty_file_round_trips() {
    let bytes = serialize_safetensors(&[], &BTreeMap::new()).unwrap();
    let wf = WeightFile::from_bytes("empty", bytes).unwrap();
    assert!(wf.is_empty());
    assert_eq!(wf.tensors().count(), 0);
}
