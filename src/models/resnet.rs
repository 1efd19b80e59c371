//! ResNet with BasicBlocks (torchvision `resnet18` / `resnet34`): conv1 7x7/2 -> BN ->
//! ReLU -> maxpool -> layer1..layer4 (block counts read from the keys; the first block
//! of layers 2+ has stride 2 and a 1x1 downsample) . BN eps = 1e-5.

use super::Builder;
use crate::error::{Error, Result};
use crate::ir::{Op, TensorId};
use edgelpr_kernels::{Activation, ConvGeom};

const EPS: f32 = 1e-5;

/// Emits the backbone; returns the tensor the head pools.
pub fn build(b: &mut Builder) -> Result<TensorId> {
    if b.has("layer1.0.conv3.weight") {
        return Err(Error::model("Bottleneck ResNets (ResNet50 and up) are not supported: only BasicBlock ResNets (18, 34)"));
    }
    let x = b.conv_bn_act(0, "conv1", "bn1", 2, EPS, Activation::Relu)?;
    b.tap("relu", x);
    let c = b.g.channels(x);
    let mut x = b.node(
        "maxpool",
        Op::MaxPool(ConvGeom::square(3, 2, 1)),
        vec![x],
        c,
    );
    b.tap("maxpool", x);
    let mut layer = 1;
    while b.has(&format!("layer{layer}.0.conv1.weight")) {
        let mut block = 0;
        while b.has(&format!("layer{layer}.{block}.conv1.weight")) {
            let stride = if layer > 1 && block == 0 { 2 } else { 1 };
            x = basic_block(b, x, &format!("layer{layer}.{block}"), stride)?;
            block += 1;
        }
        b.tap(&format!("layer{layer}"), x);
        layer += 1;
    }
    if layer == 1 {
        return Err(Error::model(
            "ResNet weights without `layer1.0.conv1.weight`",
        ));
    }
    Ok(x)
}

/// `relu(bn2(conv2(relu(bn1(conv1(x))))) + identity)`, identity = downsample(x) if present.
fn basic_block(b: &mut Builder, x: TensorId, p: &str, stride: usize) -> Result<TensorId> {
    let identity = if b.has(&format!("{p}.downsample.0.weight")) {
        b.conv_bn_act(
            x,
            &format!("{p}.downsample.0"),
            &format!("{p}.downsample.1"),
            stride,
            EPS,
            Activation::None,
        )?
    } else {
        x
    };
    let y = b.conv_bn_act(
        x,
        &format!("{p}.conv1"),
        &format!("{p}.bn1"),
        stride,
        EPS,
        Activation::Relu,
    )?;
    let y = b.conv_bn_act(
        y,
        &format!("{p}.conv2"),
        &format!("{p}.bn2"),
        1,
        EPS,
        Activation::None,
    )?;
    let c = b.g.channels(y);
    if b.g.channels(identity) != c {
        return Err(Error::model(format!(
            "`{p}`: residual has {} channels, block output {c}, and no downsample",
            b.g.channels(identity)
        )));
    }
    let sum = b.node(
        format!("{p}.add"),
        Op::Add(Activation::None),
        vec![y, identity],
        c,
    );
    Ok(b.act(sum, Activation::Relu, p))
}
