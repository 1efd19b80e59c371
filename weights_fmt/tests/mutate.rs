//! Property-ish robustness: mutated and truncated copies of a real file never panic.

mod common;

use edgelpr_weights::{Limits, WeightFile};

/// xorshift64*: deterministic, no extra crate.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Loads `bytes` and, if accepted, touches every tensor the way a consumer would.
fn exercise(bytes: Vec<u8>, limits: &Limits) -> bool {
    match WeightFile::from_bytes_with_limits("mutant", bytes, limits) {
        Ok(wf) => {
            for t in wf.tensors() {
                assert_eq!(t.data.len(), t.numel() * t.dtype.size());
                let _ = t.to_f32_vec();
                let _ = wf.f32_tensor(t.name, t.shape);
                assert!(wf.get(t.name).is_some());
            }
            let _ = wf.check_finite();
            let _ = edgelpr_weights::KeyMap::new(&wf).unused();
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

#[test]
fn mutations_never_panic() {
    let orig =
        std::fs::read(common::repo_fixtures().join("tiny_shufflenet_v2.safetensors")).unwrap();
    let header_end = 8 + u64::from_le_bytes(orig[..8].try_into().unwrap()) as usize;
    let limits = Limits::default();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (mut ok, mut rejected) = (0, 0);
    let interesting = b"{}[]\",:0123456789-.e\\u ";
    for round in 0..3000 {
        let mut b = orig.clone();
        let flips = 1 + rng.below(4);
        for _ in 0..flips {
            // Mostly in the prefix and header, where the structure is.
            let pos = if rng.below(8) == 0 {
                rng.below(b.len())
            } else {
                rng.below(header_end)
            };
            b[pos] = match rng.below(3) {
                0 => b[pos] ^ (1 << rng.below(8)),
                1 => interesting[rng.below(interesting.len())],
                _ => rng.next() as u8,
            };
        }
        if round % 5 == 0 {
            let cut = rng.below(b.len() + 1);
            b.truncate(cut);
        }
        if exercise(b, &limits) {
            ok += 1;
        } else {
            rejected += 1;
        }
    }
    // Every truncation of the prefix+header, and a few of the data.
    for cut in (0..header_end.min(4096)).chain([header_end + 1, orig.len() - 1]) {
        assert!(
            !exercise(orig[..cut].to_vec(), &limits),
            "cut at {cut} accepted"
        );
    }
    assert!(exercise(orig.clone(), &limits));
    println!("mutants: {ok} accepted, {rejected} rejected");
    assert!(rejected > 0);
}

#[test]
fn random_headers_never_panic() {
    let mut rng = Rng(42);
    let alphabet = b"{}[]\",:0123456789-.eE\\u \"dtype\"shape\"data_offsets\"F32\"__metadata__";
    for _ in 0..5000 {
        let n = rng.below(80);
        let h: Vec<u8> = (0..n)
            .map(|_| alphabet[rng.below(alphabet.len())])
            .collect();
        let mut b = (h.len() as u64).to_le_bytes().to_vec();
        b.extend_from_slice(&h);
        b.extend((0..rng.below(16)).map(|_| rng.next() as u8));
        exercise(b, &Limits::default());
    }
}
