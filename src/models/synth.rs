//! Seeded random weights with torchvision's key names and shapes, for the three
//! standard architectures (and narrow variants used by tests).
//!
//! `edgelpr bench` runs on these when no weight file is given: speed does not depend on
//! the values. They go through the same loader as a real file (serialised to
//! safetensors bytes, then parsed), so the benchmark exercises the real path.

use super::Family;
use crate::error::Result;
use edgelpr_weights::{serialize_safetensors, OwnedTensor, WeightFile};
use std::collections::BTreeMap;

/// An architecture to synthesise.
#[derive(Clone, Debug, PartialEq)]
pub enum SynthArch {
    /// ShuffleNetV2 with `repeats` units per stage and `channels` = [conv1, stage2,
    /// stage3, stage4, conv5] (x1.0: [4, 8, 4], [24, 116, 232, 464, 1024]).
    ShuffleNetV2 {
        /// Units per stage.
        repeats: Vec<usize>,
        /// Channel counts.
        channels: Vec<usize>,
    },
    /// MobileNetV3-Large with a width multiplier (1.0 = torchvision's default).
    MobileNetV3Large {
        /// Width multiplier.
        width: f32,
    },
    /// BasicBlock ResNet: blocks per layer and layer widths (ResNet18: [2, 2, 2, 2],
    /// [64, 128, 256, 512]).
    ResNet {
        /// Blocks per layer.
        blocks: Vec<usize>,
        /// Layer widths.
        widths: Vec<usize>,
    },
}

impl SynthArch {
    /// A named preset: `shufflenet_v2` (x1.0), `mobilenet_v3_large`, `resnet18`,
    /// `resnet34`.
    pub fn preset(name: &str) -> Option<SynthArch> {
        Some(match name {
            "shufflenet_v2" | "shufflenet_v2_x1_0" => SynthArch::ShuffleNetV2 {
                repeats: vec![4, 8, 4],
                channels: vec![24, 116, 232, 464, 1024],
            },
            "mobilenet_v3_large" => SynthArch::MobileNetV3Large { width: 1.0 },
            "resnet18" => SynthArch::ResNet {
                blocks: vec![2, 2, 2, 2],
                widths: vec![64, 128, 256, 512],
            },
            "resnet34" => SynthArch::ResNet {
                blocks: vec![3, 4, 6, 3],
                widths: vec![64, 128, 256, 512],
            },
            _ => return None,
        })
    }

    /// The family it belongs to.
    pub fn family(&self) -> Family {
        match self {
            SynthArch::ShuffleNetV2 { .. } => Family::ShuffleNetV2,
            SynthArch::MobileNetV3Large { .. } => Family::MobileNetV3Large,
            SynthArch::ResNet { .. } => Family::ResNet,
        }
    }
}

/// A state_dict writer with a seeded generator.
struct Dict {
    tensors: Vec<OwnedTensor>,
    state: u64,
}

impl Dict {
    fn uniform(&mut self) -> f32 {
        // splitmix64
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }

    fn put(&mut self, name: String, shape: Vec<usize>, lo: f32, hi: f32) {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| lo + (hi - lo) * self.uniform()).collect();
        self.tensors.push(OwnedTensor::from_f32(name, shape, &v));
    }

    /// A conv weight with He-uniform scale.
    fn conv(&mut self, name: &str, oc: usize, icg: usize, k: usize) {
        let a = (6.0 / (icg * k * k) as f32).sqrt();
        self.put(format!("{name}.weight"), vec![oc, icg, k, k], -a, a);
    }

    fn bn(&mut self, name: &str, c: usize) {
        self.put(format!("{name}.weight"), vec![c], 0.4, 0.8);
        self.put(format!("{name}.bias"), vec![c], -0.1, 0.1);
        self.put(format!("{name}.running_mean"), vec![c], -0.1, 0.1);
        self.put(format!("{name}.running_var"), vec![c], 0.5, 1.5);
    }

    fn linear(&mut self, name: &str, out: usize, inp: usize, bias: bool) {
        let a = (1.0 / inp as f32).sqrt();
        self.put(format!("{name}.weight"), vec![out, inp], -a, a);
        if bias {
            self.put(format!("{name}.bias"), vec![out], -a, a);
        }
    }
}

/// torchvision's `_make_divisible(v, 8)`.
pub fn make_divisible(v: f32) -> usize {
    let d = 8usize;
    let mut nv = d.max(((v + d as f32 / 2.0) as usize) / d * d);
    if (nv as f32) < 0.9 * v {
        nv += d;
    }
    nv
}

/// torchvision's MobileNetV3-Large table: (in, kernel, expanded, out, SE).
const MBV3: [(usize, usize, usize, usize, bool); 15] = [
    (16, 3, 16, 16, false),
    (16, 3, 64, 24, false),
    (24, 3, 72, 24, false),
    (24, 5, 72, 40, true),
    (40, 5, 120, 40, true),
    (40, 5, 120, 40, true),
    (40, 3, 240, 80, false),
    (80, 3, 200, 80, false),
    (80, 3, 184, 80, false),
    (80, 3, 184, 80, false),
    (80, 3, 480, 112, true),
    (112, 3, 672, 112, true),
    (112, 5, 672, 160, true),
    (160, 5, 960, 160, true),
    (160, 5, 960, 160, true),
];

/// The state_dict of `arch` with a `d`-dimensional head, values from `seed`.
pub fn state_dict(arch: &SynthArch, d: usize, seed: u64) -> Vec<OwnedTensor> {
    let mut s = Dict {
        tensors: Vec::new(),
        state: seed,
    };
    match arch {
        SynthArch::ShuffleNetV2 { repeats, channels } => {
            s.conv("conv1.0", channels[0], 3, 3);
            s.bn("conv1.1", channels[0]);
            let mut inp = channels[0];
            for (si, &reps) in repeats.iter().enumerate() {
                let oup = channels[si + 1];
                let bf = oup / 2;
                for u in 0..reps {
                    let p = format!("stage{}.{u}", si + 2);
                    let in2 = if u == 0 { inp } else { bf };
                    if u == 0 {
                        s.conv(&format!("{p}.branch1.0"), inp, 1, 3);
                        s.bn(&format!("{p}.branch1.1"), inp);
                        s.conv(&format!("{p}.branch1.2"), bf, inp, 1);
                        s.bn(&format!("{p}.branch1.3"), bf);
                    }
                    s.conv(&format!("{p}.branch2.0"), bf, in2, 1);
                    s.bn(&format!("{p}.branch2.1"), bf);
                    s.conv(&format!("{p}.branch2.3"), bf, 1, 3);
                    s.bn(&format!("{p}.branch2.4"), bf);
                    s.conv(&format!("{p}.branch2.5"), bf, bf, 1);
                    s.bn(&format!("{p}.branch2.6"), bf);
                }
                inp = oup;
            }
            let last = channels[repeats.len() + 1];
            s.conv("conv5.0", last, inp, 1);
            s.bn("conv5.1", last);
            s.linear("fc", d, last, true);
        }
        SynthArch::MobileNetV3Large { width } => {
            let adj = |c: usize| make_divisible(c as f32 * width);
            let stem = adj(16);
            s.conv("features.0.0", stem, 3, 3);
            s.bn("features.0.1", stem);
            let mut inp = stem;
            for (i, &(_, k, exp, out, se)) in MBV3.iter().enumerate() {
                let p = format!("features.{}.block", i + 1);
                let (e, o) = (adj(exp), adj(out));
                let mut j = 0;
                if e != inp {
                    s.conv(&format!("{p}.0.0"), e, inp, 1);
                    s.bn(&format!("{p}.0.1"), e);
                    j += 1;
                }
                s.conv(&format!("{p}.{j}.0"), e, 1, k);
                s.bn(&format!("{p}.{j}.1"), e);
                j += 1;
                if se {
                    let sq = make_divisible((e / 4) as f32);
                    s.conv(&format!("{p}.{j}.fc1"), sq, e, 1);
                    s.put(format!("{p}.{j}.fc1.bias"), vec![sq], -0.1, 0.1);
                    s.conv(&format!("{p}.{j}.fc2"), e, sq, 1);
                    s.put(format!("{p}.{j}.fc2.bias"), vec![e], -0.1, 0.1);
                    j += 1;
                }
                s.conv(&format!("{p}.{j}.0"), o, e, 1);
                s.bn(&format!("{p}.{j}.1"), o);
                inp = o;
            }
            let last = 6 * inp;
            s.conv("features.16.0", last, inp, 1);
            s.bn("features.16.1", last);
            s.linear("classifier", d, last, true);
        }
        SynthArch::ResNet { blocks, widths } => {
            s.conv("conv1", widths[0], 3, 7);
            s.bn("bn1", widths[0]);
            let mut inp = widths[0];
            for (li, (&nb, &w)) in blocks.iter().zip(widths).enumerate() {
                for bi in 0..nb {
                    let p = format!("layer{}.{bi}", li + 1);
                    let stride = if li > 0 && bi == 0 { 2 } else { 1 };
                    s.conv(&format!("{p}.conv1"), w, inp, 3);
                    s.bn(&format!("{p}.bn1"), w);
                    s.conv(&format!("{p}.conv2"), w, w, 3);
                    s.bn(&format!("{p}.bn2"), w);
                    if stride != 1 || inp != w {
                        s.conv(&format!("{p}.downsample.0"), w, inp, 1);
                        s.bn(&format!("{p}.downsample.1"), w);
                    }
                    inp = w;
                }
            }
            s.linear("fc", d, inp, true);
        }
    }
    s.tensors
}

/// `arch`'s random weights as an in-memory safetensors file (with `arch` and
/// `descriptor_dim` metadata), parsed by the real loader.
pub fn weight_file(arch: &SynthArch, d: usize, seed: u64) -> Result<WeightFile> {
    let mut meta = BTreeMap::new();
    meta.insert("arch".to_string(), arch.family().name().to_string());
    meta.insert("descriptor_dim".to_string(), d.to_string());
    meta.insert(
        "producer".to_string(),
        "edgelpr synthetic weights".to_string(),
    );
    let bytes = serialize_safetensors(&state_dict(arch, d, seed), &meta)?;
    Ok(WeightFile::from_bytes(
        &format!("<synthetic {}>", arch.family()),
        bytes,
    )?)
}
