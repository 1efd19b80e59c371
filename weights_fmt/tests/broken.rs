//! Broken files: each gives its specific error kind, naming the file (and tensor).

mod common;

use common::raw;
use edgelpr_weights::{Dtype, Limits, WeightError, WeightErrorKind as K, WeightFile};

const F: &str = "broken.safetensors";

fn err(bytes: Vec<u8>) -> WeightError {
    err_with(bytes, &Limits::default())
}

fn err_with(bytes: Vec<u8>, limits: &Limits) -> WeightError {
    match WeightFile::from_bytes_with_limits(F, bytes, limits) {
        Ok(_) => panic!("accepted a broken file"),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(F), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
            assert_eq!(e.file, F);
            if let Some(t) = &e.tensor {
                assert!(msg.contains(&format!("tensor {t:?}")), "{msg}");
            }
            e
        }
    }
}

fn tensor_err(bytes: Vec<u8>, tensor: &str) -> K {
    let e = err(bytes);
    assert_eq!(e.tensor.as_deref(), Some(tensor), "{e}");
    e.kind
}

fn one(entry: &str, data: &[u8]) -> Vec<u8> {
    raw(&format!("{{\"w\":{entry}}}"), data)
}

fn bad_json(header: &str) -> String {
    match err(raw(header, &[0; 64])).kind {
        K::BadJson { msg, .. } => msg,
        k => panic!("{header}: expected BadJson, got {k:?}"),
    }
}

fn tiny() -> Vec<u8> {
    std::fs::read(common::repo_fixtures().join("tiny_shufflenet_v2.safetensors")).unwrap()
}

#[test]
fn empty_file() {
    assert_eq!(err(vec![]).kind, K::TooSmall { len: 0 });
    let path = common::temp_path("empty");
    std::fs::write(&path, b"").unwrap();
    let e = WeightFile::open(&path).unwrap_err();
    let _ = std::fs::remove_file(&path);
    assert_eq!(e.kind, K::TooSmall { len: 0 });
    assert!(e.to_string().starts_with(&path.display().to_string()));
}

#[test]
fn seven_bytes() {
    assert_eq!(err(vec![1; 7]).kind, K::TooSmall { len: 7 });
}

#[test]
fn missing_file_is_io() {
    let e = WeightFile::open("/nonexistent/model.safetensors").unwrap_err();
    assert!(
        matches!(
            e.kind,
            K::Io {
                kind: std::io::ErrorKind::NotFound,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e
        .to_string()
        .starts_with("/nonexistent/model.safetensors: "));
}

#[test]
fn header_length_huge() {
    let mut b = u64::MAX.to_le_bytes().to_vec();
    b.extend_from_slice(b"{}");
    assert_eq!(
        err(b).kind,
        K::HeaderTooLarge {
            header_len: u64::MAX,
            limit: 16 << 20
        }
    );
}

#[test]
fn header_length_beyond_file() {
    let mut b = 100u64.to_le_bytes().to_vec();
    b.extend_from_slice(b"{}          ");
    assert_eq!(
        err(b).kind,
        K::HeaderBeyondFile {
            header_len: 100,
            file_len: 20
        }
    );
}

#[test]
fn truncated_data() {
    let mut b = tiny();
    b.truncate(b.len() - 10);
    let e = err(b);
    assert!(matches!(e.kind, K::OffsetOutOfRange { .. }), "{e}");
    assert!(e.tensor.is_some());
    // Cut inside the header instead.
    let mut b = tiny();
    b.truncate(200);
    assert!(matches!(err(b).kind, K::HeaderBeyondFile { .. }));
}

#[test]
fn bad_json_variants() {
    assert!(bad_json(r#"{"w":{"dtype":"F32}"#).contains("unterminated"));
    assert!(
        bad_json(r#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},}"#)
            .contains("trailing comma")
    );
    assert!(
        bad_json(r#"{"w":{"dtype":"F32","shape":true,"data_offsets":[0,4]}}"#)
            .contains("expected '['")
    );
    assert!(bad_json(r#"{"w":null}"#).contains("expected '{'"));
    assert!(bad_json("hello").contains("expected '{'"));
    assert!(bad_json(
        r#"{"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"w":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#
    )
    .contains("duplicate key"));
    let deep = format!(
        r#"{{"w":{{"dtype":"F32","shape":{}1{}}}}}"#,
        "[".repeat(200),
        "]".repeat(200)
    );
    assert!(bad_json(&deep).contains("nested"));
    let deep = format!(r#"{{"__metadata__":{}"#, r#"{"k":"#.repeat(10_000));
    assert!(bad_json(&deep).contains("nested"));
    // Deep objects inside a tensor entry are caught as an unknown field first.
    let deep = format!(r#"{{"w":{}"#, r#"{"a":"#.repeat(10_000));
    assert!(matches!(err(raw(&deep, &[])).kind, K::BadEntry { .. }));
    // The BadJson offset points into the header.
    match err(raw(r#"{"w" x"#, &[])).kind {
        K::BadJson { offset, .. } => assert_eq!(offset, 5),
        k => panic!("{k:?}"),
    }
}

#[test]
fn trailing_whitespace_padding_is_accepted() {
    let wf = WeightFile::from_bytes(
        F,
        raw(
            "{\"w\":{\"dtype\":\"U8\",\"shape\":[2],\"data_offsets\":[0,2]}}  \t\n   ",
            &[1, 2],
        ),
    )
    .unwrap();
    assert_eq!(wf.tensor("w").unwrap().data, &[1, 2]);
}

#[test]
fn unknown_dtype() {
    let k = tensor_err(
        one(r#"{"dtype":"Q4","shape":[1],"data_offsets":[0,1]}"#, &[0]),
        "w",
    );
    assert_eq!(k, K::UnknownDtype("Q4".into()));
}

#[test]
fn negative_or_float_shape() {
    for shape in ["[-1]", "[1.5]", "[2e1]", "[\"2\"]"] {
        let e = err(one(
            &format!(r#"{{"dtype":"F32","shape":{shape},"data_offsets":[0,4]}}"#),
            &[0; 4],
        ));
        assert!(matches!(e.kind, K::BadJson { .. }), "{shape}: {e}");
        assert_eq!(e.tensor.as_deref(), Some("w"));
    }
}

#[test]
fn offsets_out_of_range() {
    let k = tensor_err(
        one(
            r#"{"dtype":"F32","shape":[4],"data_offsets":[0,16]}"#,
            &[0; 8],
        ),
        "w",
    );
    assert_eq!(
        k,
        K::OffsetOutOfRange {
            end: 16,
            data_len: 8
        }
    );
}

#[test]
fn overlapping_offsets() {
    let h = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#;
    let k = tensor_err(raw(h, &[0; 12]), "b");
    assert_eq!(k, K::Overlap { other: "a".into() });
    // Also in reverse header order: the later one in the data is named.
    let h = r#"{"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]},"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}"#;
    let e = err(raw(h, &[0; 12]));
    assert!(
        e.to_string().contains("\"a\"") && e.to_string().contains("\"b\""),
        "{e}"
    );
}

#[test]
fn gaps_and_trailing_bytes() {
    let h = r#"{"a":{"dtype":"U8","shape":[2],"data_offsets":[0,2]},"b":{"dtype":"U8","shape":[2],"data_offsets":[4,6]}}"#;
    assert_eq!(
        tensor_err(raw(h, &[0; 6]), "b"),
        K::Gap { begin: 2, end: 4 }
    );
    let e = err(raw(
        h.replace("[0,2]", "[0,4]").replace("[2]", "[4]").as_str(),
        &[0; 9],
    ));
    assert!(matches!(e.kind, K::LengthMismatch { .. }), "{e}");
    let h = r#"{"a":{"dtype":"U8","shape":[2],"data_offsets":[0,2]}}"#;
    assert_eq!(
        err(raw(h, &[0; 5])).kind,
        K::TrailingBytes {
            data_end: 2,
            data_len: 5
        }
    );
    assert!(matches!(err(raw("{}", &[0])).kind, K::TrailingBytes { .. }));
}

#[test]
fn zero_size_tensors_are_legal() {
    let h = r#"{"z":{"dtype":"F32","shape":[0,3],"data_offsets":[0,0]},"a":{"dtype":"U8","shape":[1],"data_offsets":[0,1]},"y":{"dtype":"I64","shape":[5,0],"data_offsets":[1,1]}}"#;
    let wf = WeightFile::from_bytes(F, raw(h, &[7])).unwrap();
    assert_eq!(wf.len(), 3);
    assert_eq!(wf.get("z").unwrap().numel(), 0);
    assert_eq!(wf.get("a").unwrap().data, &[7]);
}

#[test]
fn length_mismatch() {
    let k = tensor_err(
        one(
            r#"{"dtype":"F32","shape":[2],"data_offsets":[0,4]}"#,
            &[0; 4],
        ),
        "w",
    );
    assert_eq!(
        k,
        K::LengthMismatch {
            expected: 8,
            found: 4
        }
    );
}

#[test]
fn overflowing_shape_product() {
    let k = tensor_err(
        one(
            r#"{"dtype":"F32","shape":[1099511627776,1099511627776],"data_offsets":[0,4]}"#,
            &[0; 4],
        ),
        "w",
    );
    assert_eq!(k, K::SizeOverflow);
    let k = tensor_err(
        one(
            r#"{"dtype":"F64","shape":[4611686018427387904],"data_offsets":[0,8]}"#,
            &[0; 8],
        ),
        "w",
    );
    assert_eq!(k, K::SizeOverflow);
}

#[test]
fn tensor_too_large() {
    let limits = Limits {
        max_tensor_bytes: 8,
        ..Limits::default()
    };
    let e = err_with(
        one(
            r#"{"dtype":"F32","shape":[3],"data_offsets":[0,12]}"#,
            &[0; 12],
        ),
        &limits,
    );
    assert_eq!(
        e.kind,
        K::TensorTooLarge {
            bytes: 12,
            limit: 8
        }
    );
}

#[test]
fn too_many_tensors_with_a_low_limit() {
    let limits = Limits {
        max_tensors: 100,
        ..Limits::default()
    };
    let e = err_with(tiny(), &limits);
    assert_eq!(
        e.kind,
        K::TooManyTensors {
            count: 101,
            limit: 100
        }
    );
    // Header limit too.
    let limits = Limits {
        max_header_bytes: 64,
        ..Limits::default()
    };
    assert!(matches!(
        err_with(tiny(), &limits).kind,
        K::HeaderTooLarge { .. }
    ));
}

#[test]
fn rank_too_large() {
    let limits = Limits {
        max_rank: 2,
        ..Limits::default()
    };
    let e = err_with(
        one(
            r#"{"dtype":"U8","shape":[1,1,1],"data_offsets":[0,1]}"#,
            &[0],
        ),
        &limits,
    );
    assert_eq!(e.kind, K::RankTooLarge { rank: 3, limit: 2 });
    assert_eq!(e.tensor.as_deref(), Some("w"));
}

fn good() -> WeightFile {
    let h = r#"{"conv1.weight":{"dtype":"F32","shape":[1,1,1,2],"data_offsets":[0,8]},"idx":{"dtype":"I64","shape":[1],"data_offsets":[8,16]}}"#;
    let mut data = Vec::new();
    data.extend_from_slice(&1.0f32.to_le_bytes());
    data.extend_from_slice(&2.0f32.to_le_bytes());
    data.extend_from_slice(&7i64.to_le_bytes());
    WeightFile::from_bytes("models/x.safetensors", raw(h, &data)).unwrap()
}

#[test]
fn wrong_shape_for_f32_tensor() {
    let e = good()
        .f32_tensor("conv1.weight", &[1, 1, 2, 1])
        .unwrap_err();
    assert_eq!(
        e.to_string(),
        "models/x.safetensors: tensor \"conv1.weight\": shape [1, 1, 1, 2] expected [1, 1, 2, 1]"
    );
    assert_eq!(
        good().f32_tensor("conv1.weight", &[1, 1, 1, 2]).unwrap(),
        vec![1.0, 2.0]
    );
}

#[test]
fn wrong_dtype_for_f32() {
    let wf = good();
    let e = wf.f32_tensor("idx", &[1]).unwrap_err();
    assert!(
        matches!(
            e.kind,
            K::WrongDtype {
                found: Dtype::I64,
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(e.file, "models/x.safetensors");
    assert_eq!(e.tensor.as_deref(), Some("idx"));
    let e = wf.tensor("idx").unwrap().to_f32_vec().unwrap_err();
    assert!(matches!(e.kind, K::WrongDtype { .. }));
    assert_eq!(e.in_file(wf.name()).file, "models/x.safetensors");
}

#[test]
fn missing_tensor() {
    let wf = good();
    assert!(wf.get("fc.weight").is_none());
    let e = wf.tensor("fc.weight").unwrap_err();
    assert_eq!(e.kind, K::Missing);
    assert_eq!(
        e.to_string(),
        "models/x.safetensors: tensor \"fc.weight\": tensor not found"
    );
    assert_eq!(
        wf.f32_tensor("fc.weight", &[1]).unwrap_err().kind,
        K::Missing
    );
}

#[test]
fn nan_weight_caught_by_check_finite() {
    good().check_finite().unwrap();
    for (dtype, bytes) in [
        (
            "F32",
            [1.0f32, f32::NAN]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        ),
        ("F16", [0u8, 0, 0x00, 0x7c].to_vec()),
        ("BF16", [0u8, 0, 0x80, 0xff].to_vec()),
    ] {
        let n = bytes.len();
        let h = format!(
            r#"{{"ok":{{"dtype":"I32","shape":[1],"data_offsets":[0,4]}},"bn.weight":{{"dtype":"{dtype}","shape":[2],"data_offsets":[4,{}]}}}}"#,
            4 + n
        );
        let mut data = vec![0xff; 4]; // an I32 -1: not a float, never "non-finite"
        data.extend_from_slice(&bytes);
        let wf = WeightFile::from_bytes(F, raw(&h, &data)).unwrap();
        let e = wf.check_finite().unwrap_err();
        assert_eq!(e.kind, K::NonFinite { index: 1 }, "{dtype}");
        assert_eq!(e.tensor.as_deref(), Some("bn.weight"));
        assert!(e.to_string().starts_with(F));
    }
}
