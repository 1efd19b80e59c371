//! Compute kernels for the EdgeLPR engine.
//!
//! Kernels know memory and math, nothing else: they take raw slices plus shapes and
//! strides, never allocate in their hot loops, and never see a file or a graph.
//!
//! Activations are **NHWC** with an explicit pixel stride ([`Nhwc`]): channels are the
//! innermost, contiguous dimension, so a SIMD register holds consecutive channels of one
//! pixel (what XNNPACK and ncnn's packed layouts do). A pixel stride larger than the
//! channel count lets a kernel read or write a channel slice of a wider tensor in place,
//! which is how split and concat avoid copies.
//!
//! Every optimised kernel has a plain scalar reference beside it (`*_ref`), and the
//! tests compare the two over many shapes.

// Kernel entry points take raw slices plus their shapes, strides and epilogue (no
// descriptor structs in the hot call path), so argument lists are long by design.
#![allow(clippy::too_many_arguments)]

pub mod activation;
pub mod amx;
pub mod channels;
pub mod conv_igemm_f16;
pub mod conv_igemm_f32;
pub mod conv_ref;
pub mod conv_stem_f16;
pub mod conv_stem_f32;
pub mod conv_winograd_f32;
pub mod convert_f16;
pub mod dwconv_f16;
pub mod dwconv_f32;
pub mod eltwise_f16;
pub mod eltwise_f32;
pub mod epilogue_f16;
pub mod expand_dw_f16;
pub mod expand_dw_f32;
pub mod gemm_f16;
pub mod gemm_f16_amx;
pub mod gemm_f32;
pub mod isa;
pub mod isa_f16;
pub mod layout;
pub mod peak;
pub mod pool_f16;
pub mod pool_f32;
pub mod qconv_igemm_u8s8;
pub mod qconv_stem_u8s8;
pub mod qdwconv_u8s8;
pub mod qeltwise_u8;
pub mod qgemm_u8s8;
mod qgemm_u8s8_amx;
pub mod qpath;
pub mod qpool_u8;
pub mod requant;
mod simd;
pub mod ukernel_f32;

pub use activation::Activation;
pub use isa::Isa;
pub use layout::{ConvGeom, Epilogue, Nhwc};
