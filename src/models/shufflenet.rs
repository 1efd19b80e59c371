//! ShuffleNetV2 (torchvision `ShuffleNetV2`, any width): conv1 -> maxpool ->
//! stage2..stageN of InvertedResidual units (the first of each stage strided, with two
//! branches; the rest split the channels in half, transform one half, concat, shuffle)
//! -> conv5. BN eps = 1e-5.

use super::Builder;
use crate::error::{Error, Result};
use crate::ir::{Op, TensorId};
use edgelpr_kernels::{Activation, ConvGeom};

const EPS: f32 = 1e-5;
const RELU: Activation = Activation::Relu;

/// Emits the backbone; returns the tensor the head pools.
pub fn build(b: &mut Builder) -> Result<TensorId> {
    let x = b.conv_bn_act(0, "conv1.0", "conv1.1", 2, EPS, RELU)?;
    b.tap("conv1", x);
    let c = b.g.channels(x);
    let mut x = b.node(
        "maxpool",
        Op::MaxPool(ConvGeom::square(3, 2, 1)),
        vec![x],
        c,
    );
    b.tap("maxpool", x);
    let mut stage = 2;
    while b.has(&format!("stage{stage}.0.branch2.0.weight")) {
        let mut unit = 0;
        loop {
            let p = format!("stage{stage}.{unit}");
            if !b.has(&format!("{p}.branch2.0.weight")) {
                break;
            }
            x = unit_forward(b, x, &p)?;
            unit += 1;
        }
        b.tap(&format!("stage{stage}"), x);
        stage += 1;
    }
    if stage == 2 {
        return Err(Error::model(
            "ShuffleNetV2 weights without any stage (`stage2.0.branch2.0.weight` missing)",
        ));
    }
    let x = b.conv_bn_act(x, "conv5.0", "conv5.1", 1, EPS, RELU)?;
    b.tap("conv5", x);
    Ok(x)
}

/// `branch2`: 1x1 -> BN -> ReLU -> dw3x3 (stride) -> BN -> 1x1 -> BN -> ReLU.
fn branch2(b: &mut Builder, x: TensorId, p: &str, stride: usize) -> Result<TensorId> {
    let y = b.conv_bn_act(
        x,
        &format!("{p}.branch2.0"),
        &format!("{p}.branch2.1"),
        1,
        EPS,
        RELU,
    )?;
    let y = b.conv_bn_act(
        y,
        &format!("{p}.branch2.3"),
        &format!("{p}.branch2.4"),
        stride,
        EPS,
        Activation::None,
    )?;
    b.conv_bn_act(
        y,
        &format!("{p}.branch2.5"),
        &format!("{p}.branch2.6"),
        1,
        EPS,
        RELU,
    )
}

/// One InvertedResidual unit, then the 2-group channel shuffle.
fn unit_forward(b: &mut Builder, x: TensorId, p: &str) -> Result<TensorId> {
    let (a, c2) = if b.has(&format!("{p}.branch1.0.weight")) {
        let y = b.conv_bn_act(
            x,
            &format!("{p}.branch1.0"),
            &format!("{p}.branch1.1"),
            2,
            EPS,
            Activation::None,
        )?;
        let a = b.conv_bn_act(
            y,
            &format!("{p}.branch1.2"),
            &format!("{p}.branch1.3"),
            1,
            EPS,
            RELU,
        )?;
        (a, branch2(b, x, p, 2)?)
    } else {
        let c = b.g.channels(x);
        if !c.is_multiple_of(2) {
            return Err(Error::model(format!(
                "`{p}`: cannot split {c} channels in half"
            )));
        }
        let x1 = b.node(
            format!("{p}.split0"),
            Op::Slice { start: 0 },
            vec![x],
            c / 2,
        );
        let x2 = b.node(
            format!("{p}.split1"),
            Op::Slice { start: c / 2 },
            vec![x],
            c / 2,
        );
        (x1, branch2(b, x2, p, 1)?)
    };
    let c = b.g.channels(a) + b.g.channels(c2);
    if !c.is_multiple_of(2) {
        // The 2-group shuffle needs an even count (an odd one was a kernel panic).
        return Err(Error::model(format!(
            "`{p}`: branches give {} + {} = {c} channels, which a 2-group channel shuffle cannot split",
            b.g.channels(a),
            b.g.channels(c2)
        )));
    }
    let cat = b.node(format!("{p}.concat"), Op::Concat, vec![a, c2], c);
    Ok(b.node(p, Op::Shuffle(2), vec![cat], c))
}
