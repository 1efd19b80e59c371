//! MobileNetV3-Large (torchvision `mobilenet_v3_large`, any width multiplier), with the
//! classifier replaced by one Linear on the pooled features: features.0 (3x3/2 conv,
//! hardswish) -> 15 inverted-residual blocks -> features.16 (1x1 conv, hardswish).
//! BN eps = 1e-3.
//!
//! Shapes give each block's channels, kernel size, and whether it has an expansion
//! conv or squeeze-excitation; strides and activations are fixed by the architecture
//! (torchvision's `inverted_residual_setting`), see [`BLOCKS`].

use super::Builder;
use crate::error::{Error, Result};
use crate::ir::{Op, TensorId};
use edgelpr_kernels::Activation;

const EPS: f32 = 1e-3;
const HS: Activation = Activation::Hardswish;
const RE: Activation = Activation::Relu;

/// (stride, activation) of blocks 1..=15, from torchvision's MobileNetV3-Large table.
pub const BLOCKS: [(usize, Activation); 15] = [
    (1, RE),
    (2, RE),
    (1, RE),
    (2, RE),
    (1, RE),
    (1, RE),
    (2, HS),
    (1, HS),
    (1, HS),
    (1, HS),
    (1, HS),
    (1, HS),
    (2, HS),
    (1, HS),
    (1, HS),
];

/// Emits the backbone; returns the tensor the head pools.
pub fn build(b: &mut Builder) -> Result<TensorId> {
    let mut x = b.conv_bn_act(0, "features.0.0", "features.0.1", 2, EPS, HS)?;
    b.tap("features.0", x);
    for (i, &(stride, act)) in BLOCKS.iter().enumerate() {
        let p = format!("features.{}", i + 1);
        if !b.has(&format!("{p}.block.0.0.weight")) {
            return Err(Error::model(format!(
                "MobileNetV3-Large block `{p}` is missing (expected 15 blocks)"
            )));
        }
        x = block(b, x, &p, stride, act)?;
        b.tap(&p, x);
    }
    if b.has("features.17.block.0.0.weight") {
        return Err(Error::model(
            "more than 15 MobileNetV3 blocks: not a MobileNetV3-Large",
        ));
    }
    let x = b.conv_bn_act(x, "features.16.0", "features.16.1", 1, EPS, HS)?;
    b.tap("features.16", x);
    Ok(x)
}

/// One inverted residual: [expand 1x1] -> depthwise (stride) -> [SE] -> project 1x1,
/// plus the input when the stride is 1 and the channel count is unchanged.
fn block(
    b: &mut Builder,
    x: TensorId,
    p: &str,
    stride: usize,
    act: Activation,
) -> Result<TensorId> {
    let cin = b.g.channels(x);
    let mut layers = Vec::new();
    let mut j = 0;
    while b.has(&format!("{p}.block.{j}.0.weight")) || b.has(&format!("{p}.block.{j}.fc1.weight")) {
        layers.push(j);
        j += 1;
    }
    let is_dw = |b: &Builder, j: usize| {
        b.shape(&format!("{p}.block.{j}.0.weight"))
            .map(|s| s.len() == 4 && s[1] == 1 && s[0] > 1)
            .unwrap_or(false)
    };
    let dw = layers
        .iter()
        .copied()
        .find(|&j| is_dw(b, j))
        .ok_or_else(|| Error::model(format!("`{p}`: no depthwise convolution found")))?;
    if dw > 1 || layers.len() < dw + 2 {
        return Err(Error::model(format!("`{p}`: unexpected layer structure")));
    }
    let mut y = x;
    if dw == 1 {
        y = b.conv_bn_act(
            y,
            &format!("{p}.block.0.0"),
            &format!("{p}.block.0.1"),
            1,
            EPS,
            act,
        )?;
    }
    y = b.conv_bn_act(
        y,
        &format!("{p}.block.{dw}.0"),
        &format!("{p}.block.{dw}.1"),
        stride,
        EPS,
        act,
    )?;
    let mut next = dw + 1;
    if b.has(&format!("{p}.block.{next}.fc1.weight")) {
        y = squeeze_excitation(b, y, &format!("{p}.block.{next}"))?;
        next += 1;
    }
    if next + 1 != layers.len() {
        return Err(Error::model(format!(
            "`{p}`: unexpected layer structure after the depthwise conv"
        )));
    }
    y = b.conv_bn_act(
        y,
        &format!("{p}.block.{next}.0"),
        &format!("{p}.block.{next}.1"),
        1,
        EPS,
        Activation::None,
    )?;
    let cout = b.g.channels(y);
    if stride == 1 && cin == cout {
        y = b.node(
            format!("{p}.add"),
            Op::Add(Activation::None),
            vec![y, x],
            cout,
        );
    }
    Ok(y)
}

/// torchvision `SqueezeExcitation`: avgpool -> fc1 (1x1) -> ReLU -> fc2 (1x1) ->
/// hardsigmoid -> scale the input.
fn squeeze_excitation(b: &mut Builder, x: TensorId, p: &str) -> Result<TensorId> {
    let c = b.g.channels(x);
    let s = b.node(format!("{p}.avgpool"), Op::GlobalAvgPool, vec![x], c);
    let s = b.conv(s, &format!("{p}.fc1"), 1, true)?;
    let s = b.act(s, RE, &format!("{p}.fc1"));
    let s = b.conv(s, &format!("{p}.fc2"), 1, true)?;
    if b.g.channels(s) != c {
        return Err(Error::model(format!(
            "`{p}.fc2` gives {} channels, the block has {c}",
            b.g.channels(s)
        )));
    }
    let s = b.act(s, Activation::Hardsigmoid, &format!("{p}.fc2"));
    Ok(b.node(format!("{p}.scale"), Op::ScaleChannels, vec![x, s], c))
}
