//! The random draws of a training forward (drop-connect's masks), keyed by the samples they
//! are for: each sample of a batch brings a key (from the run's seed, the epoch and the
//! sample's index: `monoscene_data::Sample::draw_key`), and every draw is a function of that
//! key and of what it is for. One process and N data-parallel ranks then draw the same masks
//! for the same scene, whichever rank holds it and whatever else is in its batch.
//!
//! Outside a [`with_sample_keys`] scope (samples that did not come from the loader) the draws
//! come from candle's generator.

use monoscene_data::rng::Rng;
use std::cell::RefCell;

thread_local! {
    static KEYS: RefCell<Option<Vec<u64>>> = const { RefCell::new(None) };
}

/// Runs `f` with `keys` (one per sample of the batch, in batch order) keying this thread's
/// draws; the previous scope comes back afterwards, also when `f` panics.
pub fn with_sample_keys<R>(keys: &[u64], f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Vec<u64>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            KEYS.with(|k| *k.borrow_mut() = self.0.take());
        }
    }
    let _restore = Restore(KEYS.with(|k| k.borrow_mut().replace(keys.to_vec())));
    f()
}

/// A stream id for a draw site, from its name (FNV-1a).
pub(crate) fn site(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// One uniform draw in `[0, 1)` per sample for the draw site `site`, when the scope holds
/// keys for a batch of `n`; `None` outside a scope (or for another batch size).
pub(crate) fn uniforms(n: usize, site: u64) -> Option<Vec<f64>> {
    KEYS.with(|k| {
        let keys = k.borrow();
        let keys = keys.as_ref().filter(|k| k.len() == n)?;
        Some(
            keys.iter()
                .map(|&key| Rng::derive(key, site).next_f64())
                .collect(),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_follow_the_sample_not_the_batch() {
        assert!(uniforms(2, 7).is_none());
        let both = with_sample_keys(&[11, 12], || uniforms(2, site("blocks.1.0"))).unwrap();
        let first = with_sample_keys(&[11], || uniforms(1, site("blocks.1.0"))).unwrap();
        let second = with_sample_keys(&[12], || uniforms(1, site("blocks.1.0"))).unwrap();
        assert_eq!(both, [first[0], second[0]]);
        assert_ne!(both[0], both[1]);
        let other = with_sample_keys(&[11], || uniforms(1, site("blocks.1.1"))).unwrap();
        assert_ne!(other[0], first[0]);
        // Another batch size than the keys': not this scope's draws.
        assert!(with_sample_keys(&[11], || uniforms(2, 0)).is_none());
        assert!(uniforms(1, 0).is_none());
    }
}
