//! Random streams. Every random draw of a run comes from a ChaCha8 stream derived from the run
//! seed and a fixed stream id per consumer (docs/spec.md §9); nothing reads a global or OS RNG.
//! Distributions are written out here (not taken from `rand_distr`) so that their exact
//! arithmetic is part of this crate and uses `libm`.

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Stream id of the actor's initial weights.
pub const STREAM_ACTOR_INIT: u64 = 1;
/// Stream id of the critic's initial weights.
pub const STREAM_CRITIC_INIT: u64 = 2;
/// Stream id of the second critic's initial weights (TD3).
pub const STREAM_CRITIC2_INIT: u64 = 3;
/// Stream id of replay-buffer sampling.
pub const STREAM_REPLAY: u64 = 4;
/// Stream id of TD3's target-policy smoothing noise.
pub const STREAM_TD3_TARGET: u64 = 5;
/// Environment instance `i` draws its warm-up actions and exploration noise from stream
/// `STREAM_ENV_BASE + i`, whichever process steps it.
pub const STREAM_ENV_BASE: u64 = 1 << 32;

/// A named random stream whose position can be saved and restored exactly.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(into = "StreamState", from = "StreamState")]
pub struct Stream {
    seed: u64,
    rng: ChaCha8Rng,
}

impl From<Stream> for StreamState {
    fn from(s: Stream) -> StreamState {
        s.state()
    }
}

impl From<StreamState> for Stream {
    fn from(s: StreamState) -> Stream {
        Stream::restore(s)
    }
}

/// The saved position of a [`Stream`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StreamState {
    /// The run seed.
    pub seed: u64,
    /// The stream id.
    pub stream: u64,
    /// 32-bit words consumed.
    pub word_pos: u128,
}

impl Stream {
    /// The stream `id` of run `seed`: the 64-bit seed expanded by `seed_from_u64` (a fixed,
    /// documented PCG expansion in `rand_core`), then ChaCha's stream selector set to `id`.
    pub fn new(seed: u64, id: u64) -> Stream {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(id);
        Stream { seed, rng }
    }

    /// The stream at a saved position.
    pub fn restore(state: StreamState) -> Stream {
        let mut s = Stream::new(state.seed, state.stream);
        s.rng.set_word_pos(state.word_pos);
        s
    }

    /// The position, for a checkpoint.
    pub fn state(&self) -> StreamState {
        StreamState { seed: self.seed, stream: self.rng.get_stream(), word_pos: self.rng.get_word_pos() }
    }

    /// The number of 32-bit words consumed so far.
    pub fn word_pos(&self) -> u128 {
        self.rng.get_word_pos()
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.rng.next_u64()
    }

    /// Uniform on `[0, 1)` with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform on `[lo, hi)`.
    pub fn uniform_in(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in `0..n` by multiply-shift (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Standard normal by Box–Muller, one draw per two uniforms (no cached second value, so the
    /// stream position alone is the whole state).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // in (0, 1]: ln is finite
        let u2 = self.uniform();
        libm::sqrt(-2.0 * libm::log(u1)) * libm::cos(2.0 * std::f64::consts::PI * u2)
    }
}
