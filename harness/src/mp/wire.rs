//! The multi-process trainer's records on the wire: [`WireCommand`] (learner → workers, one per
//! round) and [`Record`] (a transition or an environment snapshot, in both directions). Plain
//! `#[repr(C)]` types of 64-bit words that mirror the core's [`RoundCommand`], [`Transition`] and
//! [`EnvSnapshot`] field by field; the conversions destructure the core types exhaustively, so a
//! field added there fails to compile here instead of being dropped.

use anyhow::{bail, Result};
use pireward::env::{MAX_OBS, MAX_STATE};
use pireward::iasa::{IasaState, MAX_PAST};
use pireward::train::{EnvSnapshot, RoundCommand, Transition};

use crate::shm::Plain;

/// 64-bit words of an encoded [`Transition`].
pub const TRANSITION_WORDS: usize = 2 * MAX_OBS + 9;
/// 64-bit words of an encoded [`EnvSnapshot`] (IASA's state included: `s_I`, previous `a_P`,
/// the past errors).
pub const SNAPSHOT_WORDS: usize = MAX_STATE + 6 + 2 + MAX_PAST;
const RECORD_WORDS: usize = if TRANSITION_WORDS > SNAPSHOT_WORDS { TRANSITION_WORDS } else { SNAPSHOT_WORDS };

pub const KIND_TRANSITION: u64 = 1;
pub const KIND_SNAPSHOT: u64 = 2;

/// A [`RoundCommand`] on the wire; rides in the header of the round's params sample.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct WireCommand {
    pub round: u64,
    /// 1 = warm-up (uniformly random actions), 0 = the actor plus noise.
    pub warmup: u64,
    pub noise_sigma: f64,
    /// The PI-weight curriculum's factor on `ω4` (1 when off).
    pub omega4_factor: f64,
    /// IASA's penalty fade factor `k` (1 for the reward variants).
    pub iasa_fade: f64,
}

// SAFETY: `repr(C)` of five 8-byte fields (no padding); integers and floats, so every bit
// pattern is a valid value and nothing points outside the record.
unsafe impl Plain for WireCommand {
    const TYPE_NAME: &'static str = "pireward::mp::WireCommand";
}

impl From<&RoundCommand> for WireCommand {
    fn from(c: &RoundCommand) -> WireCommand {
        let RoundCommand { round, warmup, noise_sigma, omega4_factor, iasa_fade } = *c;
        WireCommand { round, warmup: warmup as u64, noise_sigma, omega4_factor, iasa_fade }
    }
}

impl WireCommand {
    pub fn decode(&self) -> Result<RoundCommand> {
        Ok(RoundCommand {
            round: self.round,
            warmup: flag(self.warmup, "warmup")?,
            noise_sigma: self.noise_sigma,
            omega4_factor: self.omega4_factor,
            iasa_fade: self.iasa_fade,
        })
    }
}

/// One item of a batch or of the state: a transition or an environment snapshot, each field
/// stored as its 64 bits.
#[derive(Debug, Clone, Copy, PartialEq)]
#[repr(C)]
pub struct Record {
    /// [`KIND_TRANSITION`] or [`KIND_SNAPSHOT`].
    pub kind: u64,
    pub words: [u64; RECORD_WORDS],
}

impl Default for Record {
    fn default() -> Record {
        Record { kind: 0, words: [0; RECORD_WORDS] }
    }
}

// SAFETY: `repr(C)` of a `u64` and a `u64` array (no padding): every bit pattern is a valid
// value and nothing points outside the record. Meaning is given to the words only by the checked
// decoders below.
unsafe impl Plain for Record {
    const TYPE_NAME: &'static str = "pireward::mp::Record";
}

fn flag(w: u64, what: &str) -> Result<bool> {
    match w {
        0 => Ok(false),
        1 => Ok(true),
        _ => bail!("{what} is {w} on the wire, neither 0 nor 1"),
    }
}

struct Writer<'a> {
    w: &'a mut [u64],
    i: usize,
}

impl Writer<'_> {
    fn u(&mut self, v: u64) {
        self.w[self.i] = v;
        self.i += 1;
    }
    fn f(&mut self, v: f64) {
        self.u(v.to_bits());
    }
    fn fs(&mut self, v: &[f64]) {
        for &x in v {
            self.f(x);
        }
    }
}

struct Reader<'a> {
    w: &'a [u64],
    i: usize,
}

impl Reader<'_> {
    fn u(&mut self) -> u64 {
        self.i += 1;
        self.w[self.i - 1]
    }
    fn f(&mut self) -> f64 {
        f64::from_bits(self.u())
    }
    fn fs<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f())
    }
    /// An index or count (`usize` is 64 bits on every platform pireward builds for).
    fn n(&mut self) -> usize {
        self.u() as usize
    }
}

impl Record {
    pub fn transition(t: &Transition) -> Record {
        let Transition {
            obs,
            next_obs,
            action,
            action_i,
            reward,
            base_cost,
            terminal,
            episode_end,
            episode_return,
            episode_len,
            env_index,
        } = *t;
        let mut r = Record { kind: KIND_TRANSITION, ..Record::default() };
        let mut o = Writer { w: &mut r.words, i: 0 };
        o.fs(&obs);
        o.fs(&next_obs);
        o.f(action);
        o.f(action_i);
        o.f(reward);
        o.f(base_cost);
        o.u(terminal as u64);
        o.u(episode_end as u64);
        o.f(episode_return);
        o.u(episode_len as u64);
        o.u(env_index as u64);
        debug_assert_eq!(o.i, TRANSITION_WORDS);
        r
    }

    pub fn snapshot(s: &EnvSnapshot) -> Record {
        let EnvSnapshot { env_index, state, t, c_integral, episode_return, rng_word_pos, iasa } = *s;
        let IasaState { s_i, prev_a_p, past } = iasa;
        let mut r = Record { kind: KIND_SNAPSHOT, ..Record::default() };
        let mut o = Writer { w: &mut r.words, i: 0 };
        o.u(env_index as u64);
        o.fs(&state);
        o.u(t as u64);
        o.f(c_integral);
        o.f(episode_return);
        o.u(rng_word_pos as u64);
        o.u((rng_word_pos >> 64) as u64);
        o.f(s_i);
        o.f(prev_a_p);
        o.fs(&past);
        debug_assert_eq!(o.i, SNAPSHOT_WORDS);
        r
    }

    /// The transition this record holds; an error for a snapshot or a flag word other than 0/1.
    pub fn decode_transition(&self) -> Result<Transition> {
        if self.kind != KIND_TRANSITION {
            bail!("a record of kind {} where a transition belongs", self.kind);
        }
        let mut r = Reader { w: &self.words, i: 0 };
        Ok(Transition {
            obs: r.fs::<MAX_OBS>(),
            next_obs: r.fs::<MAX_OBS>(),
            action: r.f(),
            action_i: r.f(),
            reward: r.f(),
            base_cost: r.f(),
            terminal: flag(r.u(), "terminal")?,
            episode_end: flag(r.u(), "episode_end")?,
            episode_return: r.f(),
            episode_len: r.n(),
            env_index: r.n(),
        })
    }

    /// The snapshot this record holds; an error for a transition.
    pub fn decode_snapshot(&self) -> Result<EnvSnapshot> {
        if self.kind != KIND_SNAPSHOT {
            bail!("a record of kind {} where a snapshot belongs", self.kind);
        }
        let mut r = Reader { w: &self.words, i: 0 };
        Ok(EnvSnapshot {
            env_index: r.n(),
            state: r.fs::<MAX_STATE>(),
            t: r.n(),
            c_integral: r.f(),
            episode_return: r.f(),
            rng_word_pos: r.u() as u128 | (r.u() as u128) << 64,
            iasa: IasaState { s_i: r.f(), prev_a_p: r.f(), past: r.fs::<MAX_PAST>() },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transition() -> Transition {
        Transition {
            obs: std::array::from_fn(|i| {
                [1.0, -0.0, f64::MIN_POSITIVE, 3.5, 1e300, -7.25, 0.5, 1.25][i % 8] + i as f64
            }),
            next_obs: std::array::from_fn(|i| {
                if i == 7 {
                    f64::from_bits(0x7ff8_0000_0000_1234)
                } else {
                    0.1 * (i + 1) as f64
                }
            }),
            action: -0.999,
            action_i: 0.375,
            reward: -12.5,
            base_cost: 0.25,
            terminal: true,
            episode_end: true,
            episode_return: -1e3,
            episode_len: 599,
            env_index: 3,
        }
    }

    fn snapshot() -> EnvSnapshot {
        EnvSnapshot {
            env_index: 2,
            state: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            t: 17,
            c_integral: 0.125,
            episode_return: -3.0,
            rng_word_pos: u128::MAX - 5,
            iasa: IasaState { s_i: -0.3, prev_a_p: 0.7, past: std::array::from_fn(|i| i as f64 * -0.5) },
        }
    }

    #[test]
    fn records_round_trip_bit_for_bit() {
        let t = transition();
        for (terminal, episode_end) in [(true, true), (false, true), (false, false)] {
            let t = Transition { terminal, episode_end, ..t };
            let back = Record::transition(&t).decode_transition().unwrap();
            assert_eq!(back.next_obs[7].to_bits(), t.next_obs[7].to_bits());
            assert_eq!(format!("{back:?}"), format!("{t:?}"));
        }
        let s = snapshot();
        assert_eq!(Record::snapshot(&s).decode_snapshot().unwrap(), s);
        for c in [
            RoundCommand { round: 7, warmup: true, noise_sigma: 0.0, omega4_factor: 1.0, iasa_fade: 1.0 },
            RoundCommand {
                round: u64::MAX,
                warmup: false,
                noise_sigma: 0.1 + 0.2,
                omega4_factor: 1.0 / 3.0,
                iasa_fade: 0.25,
            },
        ] {
            assert_eq!(WireCommand::from(&c).decode().unwrap(), c);
        }
    }

    #[test]
    fn decoding_refuses_the_wrong_kind_and_bad_flags() {
        let t = Record::transition(&transition());
        let s = Record::snapshot(&snapshot());
        assert!(t.decode_snapshot().unwrap_err().to_string().contains("kind 1"));
        assert!(s.decode_transition().unwrap_err().to_string().contains("kind 2"));
        let mut bad = t;
        bad.words[2 * MAX_OBS + 4] = 2;
        assert!(bad.decode_transition().unwrap_err().to_string().contains("terminal is 2"));
        let c = WireCommand { round: 0, warmup: 3, noise_sigma: 0.0, omega4_factor: 1.0, iasa_fade: 1.0 };
        assert!(c.decode().unwrap_err().to_string().contains("warmup is 3"));
    }

    /// Checkpoints hold `EnvSnapshot`s; their bytes are those of the earlier layout with two
    /// `u64` word-position halves, so checkpoints written before the change still load. IASA's
    /// state is not in them (an IASA checkpoint appends it after the trainer).
    #[test]
    fn snapshot_checkpoint_bytes_are_unchanged() {
        #[derive(serde::Serialize)]
        struct Before {
            env_index: u64,
            state: [f64; MAX_STATE],
            t: u64,
            c_integral: f64,
            episode_return: f64,
            rng_word_pos_lo: u64,
            rng_word_pos_hi: u64,
        }
        let s = EnvSnapshot { iasa: IasaState::default(), ..snapshot() };
        let before = Before {
            env_index: 2,
            state: s.state,
            t: 17,
            c_integral: s.c_integral,
            episode_return: s.episode_return,
            rng_word_pos_lo: s.rng_word_pos as u64,
            rng_word_pos_hi: (s.rng_word_pos >> 64) as u64,
        };
        let bytes = postcard::to_allocvec(&s).unwrap();
        assert_eq!(bytes, postcard::to_allocvec(&before).unwrap());
        assert_eq!(postcard::from_bytes::<EnvSnapshot>(&bytes).unwrap(), s);
    }
}
