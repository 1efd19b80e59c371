//! The real PyTorch fixtures load, and agree with the `safetensors` crate's own reader.

mod common;

use edgelpr_weights::{Dtype, KeyMap, WeightFile};
use safetensors::SafeTensors;

const MODELS: [(&str, &str); 6] = [
    ("tiny_shufflenet_v2", "shufflenet_v2"),
    ("tiny_mobilenet_v3_large", "mobilenet_v3_large"),
    ("tiny_resnet18", "resnet"),
    ("shufflenet_v2_x1_0", "shufflenet_v2"),
    ("mobilenet_v3_large", "mobilenet_v3_large"),
    ("resnet18", "resnet"),
];

/// Compares every tensor of `path` with the safetensors crate's view of the same bytes.
fn check_against_oracle(path: &std::path::Path) -> WeightFile {
    let wf = WeightFile::open(path).unwrap_or_else(|e| panic!("{e}"));
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(wf.len(), st.len(), "{}", path.display());
    assert!(!wf.is_empty());
    // names() is in offset order, and matches the oracle's offset order.
    let mut ours: Vec<&str> = wf.names().collect();
    let mut theirs = st.names();
    ours.sort();
    theirs.sort();
    assert_eq!(ours, theirs);
    let starts: Vec<usize> = wf.tensors().map(|t| t.data.as_ptr() as usize).collect();
    assert!(
        starts.windows(2).all(|w| w[0] <= w[1]),
        "not in offset order"
    );
    for (name, sv) in st.iter() {
        let t = wf.get(name).unwrap_or_else(|| panic!("{name} missing"));
        assert_eq!(t.name, name);
        assert_eq!(t.dtype.name(), sv.dtype().to_string());
        assert_eq!(t.shape, sv.shape());
        assert_eq!(t.data, sv.data());
        assert_eq!(t.numel() * t.dtype.size(), sv.data().len());
        if t.dtype == Dtype::F32 {
            let oracle: Vec<f32> = sv
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect();
            let v = wf.f32_tensor(name, sv.shape()).unwrap();
            assert_eq!(v.len(), oracle.len());
            assert!(v
                .iter()
                .zip(&oracle)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let oracle_meta = header.metadata().clone().unwrap_or_default();
    assert_eq!(wf.metadata().len(), oracle_meta.len());
    for (k, v) in wf.metadata() {
        assert_eq!(oracle_meta.get(k), Some(v));
    }
    wf.check_finite().unwrap();
    wf
}

#[test]
fn shared_fixtures_load_and_match_the_oracle() {
    let Some(dir) = common::shared_fixtures() else {
        println!("skipping: shared fixtures directory not found (set EDGELPR_FIXTURES)");
        return;
    };
    for (name, arch) in MODELS {
        let wf = check_against_oracle(&dir.join(format!("{name}.safetensors")));
        assert_eq!(wf.metadata().get("arch").map(String::as_str), Some(arch));
        assert!(wf.metadata().contains_key("descriptor_dim"));
        assert_eq!(KeyMap::new(&wf).prefix(), "");
        // Shapes are as torchvision lays them out.
        let head = if arch == "mobilenet_v3_large" {
            "classifier.weight"
        } else {
            "fc.weight"
        };
        let dim: usize = wf.metadata()["descriptor_dim"].parse().unwrap();
        assert_eq!(wf.tensor(head).unwrap().shape[0], dim, "{name}");
        let stem = match arch {
            "shufflenet_v2" => "conv1.0.weight",
            "mobilenet_v3_large" => "features.0.0.weight",
            _ => "conv1.weight",
        };
        let s = wf.tensor(stem).unwrap().shape;
        assert_eq!((s.len(), s[1]), (4, 3), "{name}");

        let golden = check_against_oracle(&dir.join(format!("{name}.golden.safetensors")));
        assert!(golden.get("input").is_some() && golden.get("descriptor").is_some());
    }
}

#[test]
fn tiny_parameter_counts_match_the_readme() {
    let dir = common::repo_fixtures();
    for (name, params) in [
        ("tiny_shufflenet_v2", 21_936usize),
        ("tiny_mobilenet_v3_large", 226_592),
        ("tiny_resnet18", 178_792),
    ] {
        let wf = check_against_oracle(&dir.join(format!("{name}.safetensors")));
        let n: usize = wf
            .tensors()
            .filter(|t| !t.name.contains("running_"))
            .map(|t| t.numel())
            .sum();
        assert_eq!(n, params, "{name}");
        check_against_oracle(&dir.join(format!("{name}.golden.safetensors")));
    }
}
