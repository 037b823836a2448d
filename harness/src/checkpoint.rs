//! Binary checkpoints: a fixed header (magic, format version, config hash, payload length,
//! payload SHA-256) followed by the postcard encoding of the core's `Trainer` (for an IASA run,
//! then the postcard encoding of its instances' IASA states, docs/spec.md §12: appended, so the
//! payload of every other run keeps its layout and version; likewise, last, the actor's average
//! when `train.actor_average_rate` is on). Written atomically (temporary file,
//! fsync, rename); a damaged, foreign or other-version file is refused whole.
//!
//! The payload is a `Trainer<F>` in the learner's precision (`ddpg.precision`): parameters, Adam
//! moments, replay and best policy as f64 or f32 values. The header does not say which: the
//! config hash does (an f32 configuration's canonical text names `precision = "f32"`, an f64
//! one's leaves the key out), and every reader decodes with the precision of the configuration
//! whose hash it checks. An f64 checkpoint is byte for byte what it was before the key existed.

use std::fs::{self, File};
use std::io::Write;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use pireward::nn::Float;
use pireward::train::{hex, Trainer};
use pireward::RewardKind;
use sha2::{Digest, Sha256};

/// The first eight bytes of every pireward checkpoint.
pub const MAGIC: &[u8; 8] = b"PIRWCKPT";
/// Bump whenever the payload layout changes; older files are then refused with a clear message.
/// Version 2 (issue 13): `Metrics` gained `rate_peak_after_transient` and `rate_total_variation`,
/// and the learner carries its `[critic]` settings and PopArt statistics. Version 3 (issue 12):
/// the replay holds one record per transition instead of five arrays.
pub const FORMAT_VERSION: u32 = 3;
const HEADER_LEN: usize = 8 + 4 + 32 + 8 + 32;

/// Encode `trainer` behind the header.
pub fn encode<F: Float>(trainer: &Trainer<F>, config_hash: &[u8; 32]) -> Result<Vec<u8>> {
    let mut payload = postcard::to_stdvec(trainer).context("cannot encode the checkpoint")?;
    if trainer.kind.is_iasa() {
        let states = postcard::to_stdvec(&trainer.iasa_states()).context("cannot encode the IASA states")?;
        payload.extend_from_slice(&states);
    }
    if let Some(avg) = &trainer.actor_average {
        payload.extend_from_slice(&postcard::to_stdvec(avg).context("cannot encode the actor's average")?);
    }
    let mut out = Vec::with_capacity(HEADER_LEN + payload.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    out.extend_from_slice(config_hash);
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&Sha256::digest(&payload));
    out.extend_from_slice(&payload);
    Ok(out)
}

/// Decode a checkpoint, checking every header field; `expected_hash` is the resolved config's,
/// whose `ddpg.precision` is `F`.
pub fn decode<F: Float>(bytes: &[u8], expected_hash: &[u8; 32], origin: &Path) -> Result<Trainer<F>> {
    let payload = checked_payload(bytes, Some(expected_hash), origin)?;
    let o = origin.display();
    let (mut trainer, mut rest) = postcard::take_from_bytes::<Trainer<F>>(payload)
        .map_err(|e| anyhow!("checkpoint {o}: cannot decode the payload: {e}"))?;
    if trainer.kind.is_iasa() {
        let (states, after): (Vec<pireward::iasa::IasaState>, _) = postcard::take_from_bytes(rest)
            .map_err(|e| anyhow!("checkpoint {o}: cannot decode the IASA states: {e}"))?;
        trainer.set_iasa_states(&states).map_err(|e| anyhow!("checkpoint {o}: {e}"))?;
        rest = after;
    }
    // The config hash says whether the average is on (`train.actor_average_rate` enters the
    // canonical text only when it is), so a checkpoint of this hash has it exactly when the
    // configuration asks for it.
    if !rest.is_empty() {
        let (avg, after): (Vec<F>, _) = postcard::take_from_bytes(rest)
            .map_err(|e| anyhow!("checkpoint {o}: cannot decode the actor's average: {e}"))?;
        if avg.len() != trainer.learner.actor.params.len() {
            bail!(
                "checkpoint {o}: the actor's average has {} values, the actor {}",
                avg.len(),
                trainer.learner.actor.params.len()
            );
        }
        trainer.actor_average = Some(avg);
        rest = after;
    }
    if !rest.is_empty() {
        bail!("checkpoint {o}: {} bytes after the trainer", rest.len());
    }
    Ok(trainer)
}

/// The reward variant and seed of a checkpoint (the first fields of its payload, whatever its
/// precision), checking magic, version, length and checksum but not the config hash: what a
/// reader needs to compute the hash it then decodes with.
pub fn probe(bytes: &[u8], origin: &Path) -> Result<(RewardKind, u64)> {
    let payload = checked_payload(bytes, None, origin)?;
    postcard::take_from_bytes::<(RewardKind, u64)>(payload)
        .map(|(v, _)| v)
        .map_err(|e| anyhow!("checkpoint {}: cannot decode the payload: {e}", origin.display()))
}

/// The payload after every header check (the config hash only if `expected_hash` is given).
fn checked_payload<'b>(bytes: &'b [u8], expected_hash: Option<&[u8; 32]>, origin: &Path) -> Result<&'b [u8]> {
    let o = origin.display();
    if bytes.len() < HEADER_LEN {
        bail!("checkpoint {o}: truncated ({} bytes, the header alone is {HEADER_LEN})", bytes.len());
    }
    if &bytes[..8] != MAGIC {
        bail!("checkpoint {o}: not a pireward checkpoint (wrong magic number)");
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
        bail!("checkpoint {o}: format version {version}, this build reads version {FORMAT_VERSION}");
    }
    let hash: [u8; 32] = bytes[12..44].try_into().expect("32 bytes");
    let len = u64::from_le_bytes(bytes[44..52].try_into().expect("8 bytes")) as usize;
    let checksum = &bytes[52..84];
    let payload = &bytes[HEADER_LEN..];
    if payload.len() != len {
        bail!("checkpoint {o}: truncated or padded (payload is {} bytes, the header says {len})", payload.len());
    }
    if Sha256::digest(payload).as_slice() != checksum {
        bail!("checkpoint {o}: checksum mismatch (the file is corrupted)");
    }
    if let Some(expected_hash) = expected_hash.filter(|h| **h != hash) {
        bail!(
            "checkpoint {o}: it was written with a different configuration (config hash {} , now {}); \
             only train.env_steps (--env-steps) may change on --resume, and only while no learning-rate or noise schedule is on",
            hex(&hash),
            hex(expected_hash)
        );
    }
    Ok(payload)
}

/// Write `bytes` to `path` atomically: a temporary file beside it, fsync, rename, fsync the dir.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        f.write_all(bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
        f.sync_all().with_context(|| format!("cannot fsync {}", tmp.display()))?;
    }
    fs::rename(&tmp, path).with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;
    use std::sync::OnceLock;

    use pireward::{Env, EnvKind, RewardKind};
    use proptest::prelude::*;

    use super::*;
    use crate::config::Source;

    const HASH: [u8; 32] = [7; 32];

    /// A real checkpoint: the smoke ACC learner after its first round.
    fn real_checkpoint() -> &'static [u8] {
        static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
        BYTES.get_or_init(|| {
            let cfg = crate::config::load(EnvKind::Acc, &Source::Smoke(EnvKind::Acc), &[]).unwrap();
            let env = Env::from_config(&cfg).unwrap();
            let mut t = Trainer::<f64>::new(&cfg, &env, RewardKind::Pi1, 3);
            let mut stepper = t.local_stepper(&cfg, &env);
            t.run_round(&cfg, &env, &mut stepper).unwrap();
            encode(&t, &HASH).unwrap()
        })
    }

    fn origin() -> PathBuf {
        PathBuf::from("/runs/x/checkpoint.bin")
    }

    #[test]
    fn the_real_checkpoint_decodes() {
        let t = decode::<f64>(real_checkpoint(), &HASH, &origin()).unwrap();
        assert_eq!((t.kind, t.seed, t.round), (RewardKind::Pi1, 3, 1));
        assert_eq!(encode(&t, &HASH).unwrap(), real_checkpoint(), "decode ∘ encode is the identity");
    }

    /// The f32 learner's checkpoint: the same header, a payload of f32 values, decode ∘ encode
    /// the identity; its parameters and replay take half the bytes of the f64 one's.
    #[test]
    fn an_f32_checkpoint_round_trips_and_is_smaller() {
        let mut cfg = crate::config::load(EnvKind::Acc, &Source::Smoke(EnvKind::Acc), &[]).unwrap();
        cfg.ddpg.precision = pireward::config::Precision::F32;
        let env = Env::from_config(&cfg).unwrap();
        let mut t = Trainer::<f32>::new(&cfg, &env, RewardKind::Pi1, 3);
        let mut stepper = t.local_stepper(&cfg, &env);
        t.run_round(&cfg, &env, &mut stepper).unwrap();
        let bytes = encode(&t, &HASH).unwrap();
        let back = decode::<f32>(&bytes, &HASH, &origin()).unwrap();
        assert_eq!(back.learner.cfg.precision, pireward::config::Precision::F32, "set from the type");
        assert_eq!(back.params_digest(), t.params_digest());
        assert_eq!(encode(&back, &HASH).unwrap(), bytes, "decode ∘ encode is the identity");
        assert_eq!(probe(&bytes, &origin()).unwrap(), (RewardKind::Pi1, 3));
        assert!(bytes.len() < real_checkpoint().len(), "{} vs {} bytes", bytes.len(), real_checkpoint().len());
    }

    /// An IASA checkpoint carries the instances' integrator, previous `a_P` and past errors
    /// after the trainer, and a run resumed from it mid-episode ends bit-identical to the
    /// uninterrupted run; a reward variant's payload is the trainer alone, as before IASA.
    #[test]
    fn an_iasa_checkpoint_carries_the_wrapper_state_and_resumes_bit_identically() {
        let cfg =
            crate::config::load(EnvKind::Lane, &Source::Smoke(EnvKind::Lane), &["iasa.past_errors=4".into()]).unwrap();
        let env = Env::from_config(&cfg).unwrap();
        let mut whole = Trainer::<f64>::new(&cfg, &env, RewardKind::Iasa, 5);
        let mut stepper = whole.local_stepper(&cfg, &env);
        let mut split = None;
        while !whole.is_done(&cfg) {
            whole.run_round(&cfg, &env, &mut stepper).unwrap();
            if whole.round == 400 {
                let bytes = encode(&whole, &HASH).unwrap();
                let back = decode::<f64>(&bytes, &HASH, &origin()).unwrap();
                assert_eq!(back.iasa_states(), whole.iasa_states());
                assert!(back.iasa_states().iter().all(|s| s.s_i != 0.0 && s.past[3] != 0.0), "mid-episode state");
                assert_eq!(encode(&back, &HASH).unwrap(), bytes, "decode ∘ encode is the identity");
                split = Some(back);
            }
        }
        let mut resumed = split.expect("the run passes round 400");
        let mut stepper = resumed.local_stepper(&cfg, &env);
        while !resumed.is_done(&cfg) {
            resumed.run_round(&cfg, &env, &mut stepper).unwrap();
        }
        assert_eq!(resumed.params_digest(), whole.params_digest());
        assert_eq!(resumed.curve_digest(), whole.curve_digest());

        let t = decode::<f64>(real_checkpoint(), &HASH, &origin()).unwrap();
        assert_eq!(&real_checkpoint()[HEADER_LEN..], postcard::to_stdvec(&t).unwrap().as_slice());
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        /// Any flipped byte anywhere is refused, with a message naming the file.
        #[test]
        fn byte_flips_are_refused_by_name(flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..8)) {
            let mut bytes = real_checkpoint().to_vec();
            let mut changed = false;
            for (i, x) in &flips {
                let i = i.index(bytes.len());
                bytes[i] ^= x;
                changed |= bytes[i] != real_checkpoint()[i];
            }
            prop_assume!(changed);
            let err = decode::<f64>(&bytes, &HASH, &origin()).expect_err("a damaged checkpoint must be refused");
            prop_assert!(format!("{err:#}").contains("/runs/x/checkpoint.bin"), "{err:#}");
        }

        /// Any truncation is refused, with a message naming the file.
        #[test]
        fn truncations_are_refused_by_name(keep in any::<prop::sample::Index>()) {
            let full = real_checkpoint();
            let bytes = &full[..keep.index(full.len())];
            let err = decode::<f64>(bytes, &HASH, &origin()).expect_err("a truncated checkpoint must be refused");
            prop_assert!(format!("{err:#}").contains("/runs/x/checkpoint.bin"), "{err:#}");
        }

        /// A damaged payload behind a header that matches it (length and checksum recomputed,
        /// as a deliberately forged file would have) reaches the postcard decoder: it must return,
        /// never panic or abort on a huge length prefix.
        #[test]
        fn forged_payloads_never_panic(
            flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 1..8),
            keep in any::<prop::sample::Index>(),
        ) {
            let mut payload = real_checkpoint()[HEADER_LEN..].to_vec();
            for (i, x) in &flips {
                let i = i.index(payload.len());
                payload[i] ^= x;
            }
            payload.truncate(keep.index(payload.len() + 1));
            let mut bytes = real_checkpoint()[..HEADER_LEN].to_vec();
            bytes[44..52].copy_from_slice(&(payload.len() as u64).to_le_bytes());
            bytes[52..84].copy_from_slice(&Sha256::digest(&payload));
            bytes.extend_from_slice(&payload);
            if let Err(e) = decode::<f64>(&bytes, &HASH, &origin()) {
                prop_assert!(format!("{e:#}").contains("/runs/x/checkpoint.bin"), "{e:#}");
            }
        }
    }
}
