//! Element-wise activations, exactly as PyTorch defines them.

/// An activation fused into a kernel's epilogue.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Activation {
    /// Identity.
    #[default]
    None,
    /// `max(x, 0)`.
    Relu,
    /// `x * relu6(x + 3) / 6` (torch.nn.Hardswish).
    Hardswish,
    /// `relu6(x + 3) / 6` (torch.nn.Hardsigmoid).
    Hardsigmoid,
}

impl Activation {
    /// Every activation, in declaration order (tests and benchmarks sweep them).
    pub const ALL: [Activation; 4] = [
        Activation::None,
        Activation::Relu,
        Activation::Hardswish,
        Activation::Hardsigmoid,
    ];

    /// Applies the activation to one value.
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::None => x,
            Activation::Relu => x.max(0.0),
            Activation::Hardswish => x * (x + 3.0).clamp(0.0, 6.0) / 6.0,
            Activation::Hardsigmoid => (x + 3.0).clamp(0.0, 6.0) / 6.0,
        }
    }

    /// Applies the activation in place to a slice.
    #[inline]
    pub fn apply_slice(self, xs: &mut [f32]) {
        match self {
            Activation::None => {}
            Activation::Relu => xs.iter_mut().for_each(|x| *x = x.max(0.0)),
            Activation::Hardswish => xs
                .iter_mut()
                .for_each(|x| *x = *x * (*x + 3.0).clamp(0.0, 6.0) / 6.0),
            Activation::Hardsigmoid => xs
                .iter_mut()
                .for_each(|x| *x = (*x + 3.0).clamp(0.0, 6.0) / 6.0),
        }
    }

    /// Short lower-case name, as printed in plans.
    pub fn name(self) -> &'static str {
        match self {
            Activation::None => "none",
            Activation::Relu => "relu",
            Activation::Hardswish => "hardswish",
            Activation::Hardsigmoid => "hardsigmoid",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_torch_definitions() {
        for i in -80..=80 {
            let x = i as f32 / 10.0;
            let relu6 = |v: f32| v.clamp(0.0, 6.0);
            assert_eq!(Activation::Relu.apply(x), if x > 0.0 { x } else { 0.0 });
            assert_eq!(Activation::Hardswish.apply(x), x * relu6(x + 3.0) / 6.0);
            assert_eq!(Activation::Hardsigmoid.apply(x), relu6(x + 3.0) / 6.0);
            let mut v = [x];
            Activation::Hardswish.apply_slice(&mut v);
            assert_eq!(v[0], Activation::Hardswish.apply(x));
        }
        assert_eq!(Activation::Hardswish.apply(-3.0), 0.0);
        assert_eq!(Activation::Hardsigmoid.apply(3.0), 1.0);
    }
}
