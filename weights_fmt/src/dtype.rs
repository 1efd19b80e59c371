//! Element types a safetensors file may declare, spelled as the format spells them.

use std::fmt;

/// The element type of a tensor, as named in a safetensors header (`"F32"`, `"BOOL"`, ...).
///
/// Only the types EdgeLPR can meet in a PyTorch `state_dict` are listed; the exotic 4/6/8-bit
/// float types and complex numbers of newer safetensors versions are rejected with
/// [`WeightErrorKind::UnknownDtype`](crate::WeightErrorKind::UnknownDtype).
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub enum Dtype {
    /// IEEE 754 binary32.
    F32,
    /// IEEE 754 binary16.
    F16,
    /// bfloat16 (the upper half of an f32).
    BF16,
    /// IEEE 754 binary64.
    F64,
    /// Signed 8-bit integer.
    I8,
    /// Unsigned 8-bit integer.
    U8,
    /// Signed 16-bit integer.
    I16,
    /// Unsigned 16-bit integer.
    U16,
    /// Signed 32-bit integer.
    I32,
    /// Unsigned 32-bit integer.
    U32,
    /// Signed 64-bit integer.
    I64,
    /// Unsigned 64-bit integer.
    U64,
    /// Boolean stored as one byte (0 or 1).
    Bool,
}

impl Dtype {
    /// Every supported dtype, in declaration order.
    pub const ALL: [Dtype; 13] = [
        Dtype::F32,
        Dtype::F16,
        Dtype::BF16,
        Dtype::F64,
        Dtype::I8,
        Dtype::U8,
        Dtype::I16,
        Dtype::U16,
        Dtype::I32,
        Dtype::U32,
        Dtype::I64,
        Dtype::U64,
        Dtype::Bool,
    ];

    /// Size of one element in bytes.
    pub fn size(self) -> usize {
        match self {
            Dtype::I8 | Dtype::U8 | Dtype::Bool => 1,
            Dtype::F16 | Dtype::BF16 | Dtype::I16 | Dtype::U16 => 2,
            Dtype::F32 | Dtype::I32 | Dtype::U32 => 4,
            Dtype::F64 | Dtype::I64 | Dtype::U64 => 8,
        }
    }

    /// The safetensors spelling: `"F32"`, `"BF16"`, `"BOOL"`, ...
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "F32",
            Dtype::F16 => "F16",
            Dtype::BF16 => "BF16",
            Dtype::F64 => "F64",
            Dtype::I8 => "I8",
            Dtype::U8 => "U8",
            Dtype::I16 => "I16",
            Dtype::U16 => "U16",
            Dtype::I32 => "I32",
            Dtype::U32 => "U32",
            Dtype::I64 => "I64",
            Dtype::U64 => "U64",
            Dtype::Bool => "BOOL",
        }
    }

    /// Parses the safetensors spelling (exact, case-sensitive); `None` for anything else.
    pub fn parse(s: &str) -> Option<Dtype> {
        Dtype::ALL.into_iter().find(|d| d.name() == s)
    }

    /// Whether this is a floating-point type (F32, F16, BF16, F64).
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::F32 | Dtype::F16 | Dtype::BF16 | Dtype::F64)
    }

    /// The matching `safetensors` crate dtype (used by the writer).
    pub(crate) fn to_safetensors(self) -> safetensors::Dtype {
        use safetensors::Dtype as S;
        match self {
            Dtype::F32 => S::F32,
            Dtype::F16 => S::F16,
            Dtype::BF16 => S::BF16,
            Dtype::F64 => S::F64,
            Dtype::I8 => S::I8,
            Dtype::U8 => S::U8,
            Dtype::I16 => S::I16,
            Dtype::U16 => S::U16,
            Dtype::I32 => S::I32,
            Dtype::U32 => S::U32,
            Dtype::I64 => S::I64,
            Dtype::U64 => S::U64,
            Dtype::Bool => S::BOOL,
        }
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_match_safetensors() {
        for d in Dtype::ALL {
            assert_eq!(Dtype::parse(d.name()), Some(d));
            assert_eq!(d.to_string(), d.name());
            assert_eq!(d.to_safetensors().to_string(), d.name());
            assert_eq!(d.to_safetensors().bitsize() / 8, d.size());
        }
        assert_eq!(Dtype::parse("f32"), None);
        assert_eq!(Dtype::parse("F8_E4M3"), None);
        assert_eq!(Dtype::parse(""), None);
    }
}
