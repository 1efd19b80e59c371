//! The quantised-model file: a safetensors file holding the source model's f32
//! `state_dict` (so the graph is rebuilt by the ordinary builders) plus the int8
//! quantisation: per-layer s8 weights with per-output-channel f32 scales, per-tensor
//! uint8 activation parameters, and the layers kept in float. See `FORMAT.md`.
//!
//! This module knows the file layout only; whether the layer and tensor names fit a
//! network is checked by the engine that rebuilds the graph.

use crate::{Dtype, OwnedTensor, WeightError, WeightErrorKind, WeightFile};
use std::collections::BTreeMap;

/// The scales a quantised file may hold. The engine's requantisation multipliers are
/// products and quotients of three scales (`a_scale * w_scale / out_scale`); inside this
/// range every one of them is a finite, normal f32 (1e-30 ..= 1e30), while real
/// calibrations sit around 1e-4 ..= 1e2. Outside it a file is refused at load, not
/// discovered as an overflow inside a kernel.
pub const SCALE_RANGE: std::ops::RangeInclusive<f32> = 1e-10..=1e10;

/// `__metadata__` key holding the format version.
pub const FORMAT_KEY: &str = "edgelpr_quant_format";
/// The version this crate writes for files without stored biases (and reads).
pub const FORMAT_VERSION: &str = "1";
/// The version written when some layer stores its own bias (`q.<layer>.bias`, after
/// cross-layer equalisation or bias correction): a version-1 reader would quietly use
/// the source model's biases instead, so it must refuse such a file. This crate reads
/// both.
pub const FORMAT_VERSION_BIASES: &str = "2";
/// Prefix of every quantisation tensor and metadata key (never a torchvision key).
pub const PREFIX: &str = "q.";

/// One quantised layer: s8 weights in the layer's own (OIHW) shape and one symmetric
/// scale per output channel (`w = scale[o] * q`).
#[derive(Clone, Debug, PartialEq)]
pub struct QuantLayer {
    /// The layer (graph node) name, e.g. `features.1.block.0.0`.
    pub name: String,
    /// Shape, output channels first.
    pub shape: Vec<usize>,
    /// `product(shape)` values in `[-127, 127]`.
    pub weight: Vec<i8>,
    /// `shape[0]` finite positive scales.
    pub scale: Vec<f32>,
    /// `shape[0]` f32 biases replacing the source model's (BN-folded) ones, when
    /// calibration changed them (equalisation, bias correction).
    pub bias: Option<Vec<f32>>,
}

/// Everything a quantised file adds to its source model.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct QuantTables {
    /// Quantised layers.
    pub layers: Vec<QuantLayer>,
    /// Activation tensor names, in the engine's tensor order.
    pub act_names: Vec<String>,
    /// Per activation tensor: scale (finite, > 0).
    pub act_scale: Vec<f32>,
    /// Per activation tensor: zero point.
    pub act_zero_point: Vec<u8>,
    /// Layers that run in float.
    pub keep_float: Vec<String>,
    /// Architecture (`shufflenet_v2`, ...).
    pub arch: String,
    /// Range-choice method (`mse`, `minmax`, `percentile:99.99`, `kl`).
    pub calibration_method: String,
    /// Calibration images.
    pub calibration_samples: usize,
    /// Weight scale choice: `mse` or `maxabs`.
    pub weight_scales: String,
    /// Whether cross-layer equalisation was applied (metadata `calibration_equalize`,
    /// absent = false).
    pub equalize: bool,
    /// Whether the biases were corrected (metadata `calibration_bias_correct`, absent =
    /// false).
    pub bias_correct: bool,
}

fn join(v: &[String]) -> String {
    v.join(",")
}

fn split(s: &str) -> Vec<String> {
    if s.is_empty() {
        Vec::new()
    } else {
        s.split(',').map(str::to_owned).collect()
    }
}

impl QuantTables {
    /// Whether `file` declares itself a quantised model.
    pub fn is_quantised(file: &WeightFile) -> bool {
        file.metadata().contains_key(FORMAT_KEY)
    }

    /// The quantisation tensors and the metadata entries to add to the source model's.
    pub fn to_tensors(&self) -> (Vec<OwnedTensor>, BTreeMap<String, String>) {
        let mut t = Vec::new();
        for l in &self.layers {
            t.push(OwnedTensor::new(
                format!("{PREFIX}{}.weight", l.name),
                Dtype::I8,
                l.shape.clone(),
                l.weight.iter().map(|&v| v as u8).collect(),
            ));
            t.push(OwnedTensor::from_f32(
                format!("{PREFIX}{}.scale", l.name),
                vec![l.scale.len()],
                &l.scale,
            ));
            if let Some(b) = &l.bias {
                t.push(OwnedTensor::from_f32(
                    format!("{PREFIX}{}.bias", l.name),
                    vec![b.len()],
                    b,
                ));
            }
        }
        let n = self.act_names.len();
        t.push(OwnedTensor::from_f32(
            format!("{PREFIX}act.scale"),
            vec![n],
            &self.act_scale,
        ));
        t.push(OwnedTensor::new(
            format!("{PREFIX}act.zero_point"),
            Dtype::U8,
            vec![n],
            self.act_zero_point.clone(),
        ));
        let mut m = BTreeMap::new();
        let version = if self.layers.iter().any(|l| l.bias.is_some()) {
            FORMAT_VERSION_BIASES
        } else {
            FORMAT_VERSION
        };
        m.insert(FORMAT_KEY.to_string(), version.to_string());
        m.insert(
            "calibration_equalize".to_string(),
            self.equalize.to_string(),
        );
        m.insert(
            "calibration_bias_correct".to_string(),
            self.bias_correct.to_string(),
        );
        m.insert("arch".to_string(), self.arch.clone());
        m.insert(
            "calibration_method".to_string(),
            self.calibration_method.clone(),
        );
        m.insert(
            "calibration_samples".to_string(),
            self.calibration_samples.to_string(),
        );
        m.insert("weight_scales".to_string(), self.weight_scales.clone());
        let names: Vec<String> = self.layers.iter().map(|l| l.name.clone()).collect();
        m.insert(format!("{PREFIX}layers"), join(&names));
        m.insert(format!("{PREFIX}act.names"), join(&self.act_names));
        m.insert(format!("{PREFIX}keep_float"), join(&self.keep_float));
        (t, m)
    }

    /// Reads and validates the quantisation tables of `file`.
    pub fn read(file: &WeightFile) -> Result<QuantTables, WeightError> {
        let name = file.name();
        let bad = |tensor: Option<&str>, msg: String| {
            WeightError::new(name, tensor, WeightErrorKind::BadQuant(msg))
        };
        let meta = file.metadata();
        let get = |k: &str| -> Result<&String, WeightError> {
            meta.get(k)
                .ok_or_else(|| bad(None, format!("__metadata__ has no `{k}`")))
        };
        let version = get(FORMAT_KEY)?;
        if version != FORMAT_VERSION && version != FORMAT_VERSION_BIASES {
            return Err(bad(
                None,
                format!(
                    "{FORMAT_KEY} = {version:?}; this build reads versions {FORMAT_VERSION} and {FORMAT_VERSION_BIASES}"
                ),
            ));
        }
        let flag = |k: &str| -> Result<bool, WeightError> {
            match meta.get(k).map(|s| s.trim()) {
                None | Some("false") => Ok(false),
                Some("true") => Ok(true),
                Some(o) => Err(bad(None, format!("{k} = {o:?} (expected true or false)"))),
            }
        };
        let equalize = flag("calibration_equalize")?;
        let bias_correct = flag("calibration_bias_correct")?;
        let weight_scales = get("weight_scales")?.clone();
        if weight_scales != "mse" && weight_scales != "maxabs" {
            return Err(bad(
                None,
                format!("weight_scales = {weight_scales:?} (expected mse or maxabs)"),
            ));
        }
        let calibration_samples = get("calibration_samples")?
            .trim()
            .parse::<usize>()
            .map_err(|_| bad(None, "calibration_samples is not a count".into()))?;
        let tensor = |k: &str, dtype: Dtype| {
            let t = file.tensor(k)?;
            if t.dtype != dtype {
                return Err(WeightError::new(
                    name,
                    Some(k),
                    WeightErrorKind::WrongDtype {
                        expected: match dtype {
                            Dtype::I8 => "I8",
                            Dtype::U8 => "U8",
                            _ => "F32",
                        },
                        found: t.dtype,
                    },
                ));
            }
            Ok(t)
        };
        let scales = |k: &str, n: usize| -> Result<Vec<f32>, WeightError> {
            tensor(k, Dtype::F32)?;
            let v = file.f32_tensor(k, &[n])?;
            if let Some(i) = v.iter().position(|s| !SCALE_RANGE.contains(s)) {
                return Err(bad(
                    Some(k),
                    format!(
                        "scale {} at index {i} (scales must lie in [{:e}, {:e}])",
                        v[i],
                        SCALE_RANGE.start(),
                        SCALE_RANGE.end()
                    ),
                ));
            }
            Ok(v)
        };
        let mut layers = Vec::new();
        for l in split(get(&format!("{PREFIX}layers"))?) {
            let wk = format!("{PREFIX}{l}.weight");
            let w = tensor(&wk, Dtype::I8)?;
            if w.shape.is_empty() || w.shape[0] == 0 {
                return Err(bad(
                    Some(&wk),
                    format!("shape {:?} has no output channels", w.shape),
                ));
            }
            let weight: Vec<i8> = w.data.iter().map(|&b| b as i8).collect();
            if let Some(i) = weight.iter().position(|&v| v == i8::MIN) {
                return Err(bad(
                    Some(&wk),
                    format!("value -128 at index {i} (weights are in [-127, 127])"),
                ));
            }
            let scale = scales(&format!("{PREFIX}{l}.scale"), w.shape[0])?;
            let bk = format!("{PREFIX}{l}.bias");
            let bias = if file.tensor(&bk).is_ok() {
                if version == FORMAT_VERSION {
                    return Err(bad(
                        Some(&bk),
                        format!("a stored bias needs {FORMAT_KEY} = {FORMAT_VERSION_BIASES}"),
                    ));
                }
                tensor(&bk, Dtype::F32)?;
                Some(file.f32_tensor(&bk, &[w.shape[0]])?)
            } else {
                None
            };
            layers.push(QuantLayer {
                name: l,
                shape: w.shape.to_vec(),
                weight,
                scale,
                bias,
            });
        }
        let act_names = split(get(&format!("{PREFIX}act.names"))?);
        let n = act_names.len();
        let act_scale = scales(&format!("{PREFIX}act.scale"), n)?;
        let zk = format!("{PREFIX}act.zero_point");
        let z = tensor(&zk, Dtype::U8)?;
        if z.shape != [n] {
            return Err(WeightError::new(
                name,
                Some(&zk),
                WeightErrorKind::ShapeMismatch {
                    expected: vec![n],
                    found: z.shape.to_vec(),
                },
            ));
        }
        Ok(QuantTables {
            layers,
            act_names,
            act_scale,
            act_zero_point: z.data.to_vec(),
            keep_float: split(get(&format!("{PREFIX}keep_float"))?),
            arch: get("arch")?.clone(),
            calibration_method: get("calibration_method")?.clone(),
            calibration_samples,
            weight_scales,
            equalize,
            bias_correct,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serialize_safetensors;

    fn tables() -> QuantTables {
        QuantTables {
            layers: vec![QuantLayer {
                name: "conv1".into(),
                shape: vec![2, 1, 1, 1],
                weight: vec![5, -127],
                scale: vec![0.5, 0.25],
                bias: None,
            }],
            act_names: vec!["input".into(), "conv1".into()],
            act_scale: vec![1.0 / 255.0, 0.1],
            act_zero_point: vec![0, 128],
            keep_float: vec![],
            arch: "resnet18".into(),
            calibration_method: "mse".into(),
            calibration_samples: 4,
            weight_scales: "mse".into(),
            equalize: false,
            bias_correct: false,
        }
    }

    fn file(
        t: &QuantTables,
        edit: impl Fn(&mut Vec<OwnedTensor>, &mut BTreeMap<String, String>),
    ) -> WeightFile {
        let (mut ts, mut m) = t.to_tensors();
        edit(&mut ts, &mut m);
        WeightFile::from_bytes("q.safetensors", serialize_safetensors(&ts, &m).unwrap()).unwrap()
    }

    #[test]
    fn round_trip_and_typed_errors() {
        let t = tables();
        let f = file(&t, |_, _| {});
        assert!(QuantTables::is_quantised(&f));
        assert_eq!(QuantTables::read(&f).unwrap(), t);

        let e = QuantTables::read(&file(&t, |ts, _| ts.retain(|x| x.name != "q.conv1.scale")))
            .unwrap_err();
        assert_eq!(
            (e.kind, e.tensor.as_deref()),
            (WeightErrorKind::Missing, Some("q.conv1.scale"))
        );

        for bad in [0.0f32, -1.0, f32::NAN] {
            let e = QuantTables::read(&file(&t, |ts, _| {
                for x in ts.iter_mut().filter(|x| x.name == "q.act.scale") {
                    *x = OwnedTensor::from_f32("q.act.scale", vec![2], &[bad, 0.1]);
                }
            }))
            .unwrap_err();
            assert!(
                matches!(
                    e.kind,
                    WeightErrorKind::BadQuant(_) | WeightErrorKind::NonFinite { .. }
                ),
                "{e}"
            );
            assert_eq!(e.tensor.as_deref(), Some("q.act.scale"));
        }
        let e = QuantTables::read(&file(&t, |ts, _| {
            for x in ts.iter_mut().filter(|x| x.name == "q.conv1.scale") {
                *x = OwnedTensor::from_f32("q.conv1.scale", vec![3], &[1.0, 1.0, 1.0]);
            }
        }))
        .unwrap_err();
        assert!(
            matches!(e.kind, WeightErrorKind::ShapeMismatch { .. }),
            "{e}"
        );
        let e = QuantTables::read(&file(&t, |_, m| {
            m.insert(FORMAT_KEY.into(), "3".into());
        }))
        .unwrap_err();
        assert!(
            matches!(e.kind, WeightErrorKind::BadQuant(_)) && e.to_string().contains("version"),
            "{e}"
        );
    }

    #[test]
    fn stored_biases_and_calibration_flags_round_trip_as_version_2() {
        let mut t = tables();
        t.layers[0].bias = Some(vec![0.5, -2.0]);
        t.equalize = true;
        t.bias_correct = true;
        let (_, m) = t.to_tensors();
        assert_eq!(m[FORMAT_KEY], FORMAT_VERSION_BIASES);
        assert_eq!(QuantTables::read(&file(&t, |_, _| {})).unwrap(), t);
        assert_eq!(tables().to_tensors().1[FORMAT_KEY], FORMAT_VERSION);

        let e = QuantTables::read(&file(&t, |_, m| {
            m.insert(FORMAT_KEY.into(), FORMAT_VERSION.into());
        }))
        .unwrap_err();
        assert_eq!(e.tensor.as_deref(), Some("q.conv1.bias"), "{e}");
        let e = QuantTables::read(&file(&t, |ts, _| {
            for x in ts.iter_mut().filter(|x| x.name == "q.conv1.bias") {
                *x = OwnedTensor::from_f32("q.conv1.bias", vec![3], &[1.0, 1.0, 1.0]);
            }
        }))
        .unwrap_err();
        assert!(
            matches!(e.kind, WeightErrorKind::ShapeMismatch { .. }),
            "{e}"
        );
        let e = QuantTables::read(&file(&t, |_, m| {
            m.insert("calibration_equalize".into(), "yes".into());
        }))
        .unwrap_err();
        assert!(matches!(e.kind, WeightErrorKind::BadQuant(_)), "{e}");
    }
}
