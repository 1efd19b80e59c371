//! Model builders: torchvision state_dict -> [`Graph`].
//!
//! Each family reads its widths, block counts and descriptor dimension from the tensor
//! shapes (never from assumed sizes); what shapes cannot tell (strides, which
//! activation a MobileNetV3 block uses) comes from the torchvision definition of the
//! family. The head is always global average pool -> linear -> L2 normalisation.

pub mod mobilenet_v3;
pub mod resnet;
pub mod shufflenet;
pub mod synth;

use crate::error::{Error, Result};
use crate::ir::{BatchNormOp, ConvOp, Graph, Op, TensorId};
use edgelpr_kernels::{Activation, ConvGeom};
use edgelpr_weights::KeyMap;
use std::fmt;
use std::str::FromStr;

/// A supported network family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// torchvision `shufflenet_v2_*` (any width).
    ShuffleNetV2,
    /// torchvision `mobilenet_v3_large` (any width multiplier), classifier = one Linear.
    MobileNetV3Large,
    /// torchvision ResNet with BasicBlocks (ResNet18, ResNet34).
    ResNet,
}

impl Family {
    /// The `__metadata__["arch"]` spelling.
    pub fn name(self) -> &'static str {
        match self {
            Family::ShuffleNetV2 => "shufflenet_v2",
            Family::MobileNetV3Large => "mobilenet_v3_large",
            Family::ResNet => "resnet",
        }
    }

    /// Recognises a family from its characteristic key names.
    pub fn detect(keys: &KeyMap) -> Option<Family> {
        if keys.contains("stage2.0.branch2.0.weight") && keys.contains("conv1.0.weight") {
            Some(Family::ShuffleNetV2)
        } else if keys.contains("features.0.0.weight") && keys.contains("classifier.weight") {
            Some(Family::MobileNetV3Large)
        } else if keys.contains("layer1.0.conv1.weight") && keys.contains("bn1.weight") {
            Some(Family::ResNet)
        } else {
            None
        }
    }

    /// Key prefix of the projection head's parameters.
    pub fn head_prefix(self) -> &'static str {
        match self {
            Family::MobileNetV3Large => "classifier.",
            _ => "fc.",
        }
    }
}

impl fmt::Display for Family {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Family {
    type Err = Error;
    fn from_str(s: &str) -> Result<Family> {
        match s {
            "shufflenet_v2" | "shufflenetv2" => Ok(Family::ShuffleNetV2),
            "mobilenet_v3_large" | "mobilenetv3_large" => Ok(Family::MobileNetV3Large),
            "resnet" | "resnet18" | "resnet34" => Ok(Family::ResNet),
            other => Err(Error::model(format!(
                "unknown architecture `{other}` (expected shufflenet_v2, mobilenet_v3_large or resnet)"
            ))),
        }
    }
}

/// Builds the graph for `family` from `keys`.
pub fn build(family: Family, keys: &KeyMap) -> Result<Graph> {
    let mut b = Builder::new(keys);
    let features = match family {
        Family::ShuffleNetV2 => shufflenet::build(&mut b)?,
        Family::MobileNetV3Large => mobilenet_v3::build(&mut b)?,
        Family::ResNet => resnet::build(&mut b)?,
    };
    b.head(features, family.head_prefix().trim_end_matches('.'))?;
    Ok(b.g)
}

/// Emits graph nodes while reading (and marking as used) tensors from a weight file.
pub struct Builder<'k, 'a> {
    /// The graph under construction.
    pub g: Graph,
    keys: &'k KeyMap<'a>,
}

impl<'k, 'a> Builder<'k, 'a> {
    /// A builder whose graph input has 3 channels.
    pub fn new(keys: &'k KeyMap<'a>) -> Self {
        Builder {
            g: Graph::with_input(3),
            keys,
        }
    }

    /// The weight file's name, for errors.
    fn file(&self) -> &str {
        self.keys.file().name()
    }

    /// Whether `key` exists.
    pub fn has(&self, key: &str) -> bool {
        self.keys.contains(key)
    }

    /// The shape of a tensor that must exist.
    pub fn shape(&self, key: &str) -> Result<Vec<usize>> {
        self.keys.shape(key).map(|s| s.to_vec()).ok_or_else(|| {
            Error::model(format!(
                "{}: missing tensor `{}{key}`",
                self.file(),
                self.keys.prefix()
            ))
        })
    }

    /// A tensor as f32, checked against `shape`, marked as used.
    pub fn tensor(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let v = self.keys.f32_tensor(key, shape)?;
        self.keys.mark_used(key);
        Ok(v)
    }

    /// A convolution `prefix.weight` (`[oc, ic / groups, kh, kw]`, PyTorch padding
    /// `(k - 1) / 2`), with `prefix.bias` when `bias`. Groups follow from the shapes:
    /// `ic / weight.shape[1]`.
    pub fn conv(
        &mut self,
        x: TensorId,
        prefix: &str,
        stride: usize,
        bias: bool,
    ) -> Result<TensorId> {
        let wk = format!("{prefix}.weight");
        let s = self.shape(&wk)?;
        let ic = self.g.channels(x);
        let bad = |why: &str| {
            Error::model(format!(
                "{}: tensor `{}{wk}` has shape {s:?}: {why}",
                self.file(),
                self.keys.prefix()
            ))
        };
        if s.len() != 4 || s[0] == 0 || s[1] == 0 || s[2] == 0 || s[3] == 0 {
            return Err(bad("expected a non-empty 4-D conv weight"));
        }
        let (oc, icg, kh, kw) = (s[0], s[1], s[2], s[3]);
        if !ic.is_multiple_of(icg) || oc % (ic / icg) != 0 {
            return Err(bad(&format!(
                "it cannot take the {ic} channels of the previous layer"
            )));
        }
        let weight = self.tensor(&wk, &s)?;
        let bias = if bias {
            Some(self.tensor(&format!("{prefix}.bias"), &[oc])?)
        } else {
            None
        };
        let geom = ConvGeom {
            kh,
            kw,
            sh: stride,
            sw: stride,
            ph: (kh - 1) / 2,
            pw: (kw - 1) / 2,
            dh: 1,
            dw: 1,
        };
        let op = ConvOp {
            weight,
            bias,
            oc,
            ic,
            groups: ic / icg,
            geom,
            act: Activation::None,
            residual: false,
        };
        Ok(self.g.push(prefix, Op::Conv(op), vec![x], oc))
    }

    /// BatchNorm `prefix.{weight,bias,running_mean,running_var}` with `eps`.
    pub fn bn(&mut self, x: TensorId, prefix: &str, eps: f32) -> Result<TensorId> {
        let c = [self.g.channels(x)];
        let op = BatchNormOp {
            gamma: self.tensor(&format!("{prefix}.weight"), &c)?,
            beta: self.tensor(&format!("{prefix}.bias"), &c)?,
            mean: self.tensor(&format!("{prefix}.running_mean"), &c)?,
            var: self.tensor(&format!("{prefix}.running_var"), &c)?,
            eps,
        };
        if let Some(v) = op
            .var
            .iter()
            .find(|v| v.is_nan() || **v < 0.0 || v.is_infinite())
        {
            return Err(Error::model(format!(
                "{}: `{}{prefix}.running_var` holds {v}: a variance must be finite and >= 0",
                self.file(),
                self.keys.prefix()
            )));
        }
        Ok(self.g.push(prefix, Op::BatchNorm(op), vec![x], c[0]))
    }

    /// An activation node (none: returns `x`).
    pub fn act(&mut self, x: TensorId, act: Activation, name: &str) -> TensorId {
        if act == Activation::None {
            return x;
        }
        let c = self.g.channels(x);
        self.g
            .push(format!("{name}.{}", act.name()), Op::Act(act), vec![x], c)
    }

    /// conv -> BN -> activation, torchvision's `Conv2dNormActivation` /
    /// `nn.Sequential(conv, bn, act)`.
    pub fn conv_bn_act(
        &mut self,
        x: TensorId,
        conv: &str,
        bn: &str,
        stride: usize,
        eps: f32,
        act: Activation,
    ) -> Result<TensorId> {
        let y = self.conv(x, conv, stride, false)?;
        let y = self.bn(y, bn, eps)?;
        Ok(self.act(y, act, conv))
    }

    /// Any node with its output channel count.
    pub fn node(
        &mut self,
        name: impl Into<String>,
        op: Op,
        inputs: Vec<TensorId>,
        c: usize,
    ) -> TensorId {
        self.g.push(name, op, inputs, c)
    }

    /// Records a tap named after a torchvision module.
    pub fn tap(&mut self, name: &str, t: TensorId) {
        self.g.taps.push((name.to_string(), t));
    }

    /// The head: global average pool -> `prefix` Linear -> `descriptor`, then L2 norm ->
    /// `descriptor_l2`.
    pub fn head(&mut self, x: TensorId, prefix: &str) -> Result<()> {
        let c = self.g.channels(x);
        let ws = self.shape(&format!("{prefix}.weight"))?;
        if ws.len() != 2 || ws[1] != c || ws[0] == 0 {
            return Err(Error::model(format!(
                "{}: `{}{prefix}.weight` has shape {ws:?}; the backbone ends with {c} channels, so [d, {c}] was expected",
                self.file(),
                self.keys.prefix()
            )));
        }
        let d = ws[0];
        let weight = self.tensor(&format!("{prefix}.weight"), &ws)?;
        let bias = if self.has(&format!("{prefix}.bias")) {
            Some(self.tensor(&format!("{prefix}.bias"), &[d])?)
        } else {
            None
        };
        let pooled = self.g.push("avgpool", Op::GlobalAvgPool, vec![x], c);
        let desc = self
            .g
            .push(prefix, Op::Linear { weight, bias }, vec![pooled], d);
        let l2 = self.g.push("l2norm", Op::L2Norm, vec![desc], d);
        self.g.outputs.push(("descriptor".into(), desc));
        self.g.outputs.push(("descriptor_l2".into(), l2));
        Ok(())
    }
}
