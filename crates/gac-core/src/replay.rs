//! A fixed-capacity ring buffer of transitions, sampled uniformly with replacement.
//!
//! Storage is `f32` (what the networks consume) in flat row-major arrays, so that a sampled
//! batch is a handful of contiguous `memcpy`s and can be handed to the matrix code as is. Every
//! array is allocated once at [`ReplayBuffer::new`]: a 200k-transition Hopper buffer (obs 11,
//! action 3) is about 22 MB and never grows, and a size that cannot be allocated is reported as
//! an error instead of aborting the process halfway through a run.
//!
//! Only `terminated` is stored, never `truncated`: a time-limit cut is not a terminal state, and
//! the critic target must still bootstrap from the next state there.

use std::fmt;

use rand::{Rng, RngExt};

/// Why a replay buffer could not be built.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ReplayError {
    /// Capacity, observation dimension and action dimension must all be positive.
    ZeroSize { capacity: usize, obs_dim: usize, act_dim: usize },
    /// `capacity * dim` elements could not be allocated (or overflowed `usize`).
    TooLarge { capacity: usize, dim: usize },
    /// A deserialised buffer whose fields disagree with each other.
    Inconsistent(String),
}

impl fmt::Display for ReplayError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ReplayError::ZeroSize { capacity, obs_dim, act_dim } => write!(
                f,
                "replay buffer needs capacity, obs_dim and act_dim > 0 \
                 (got capacity {capacity}, obs_dim {obs_dim}, act_dim {act_dim})"
            ),
            ReplayError::TooLarge { capacity, dim } => {
                write!(f, "replay buffer of {capacity} transitions x {dim} floats cannot be allocated")
            }
            ReplayError::Inconsistent(msg) => write!(f, "inconsistent replay buffer: {msg}"),
        }
    }
}

impl std::error::Error for ReplayError {}

/// A sampled minibatch, row-major: row `i` of `obs` is `obs[i * obs_dim..(i + 1) * obs_dim]`.
///
/// Kept by the caller and refilled by [`ReplayBuffer::sample`], so that after the first call
/// of a given size no training iteration allocates.
#[derive(Default, Clone, Debug)]
pub struct Batch {
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 for a true terminal transition, 0.0 otherwise, ready to multiply the bootstrap by
    /// `1 - terminated`.
    pub terminated: Vec<f32>,
    pub size: usize,
}

/// One stored transition, borrowed from the buffer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    pub terminated: bool,
}

/// The ring buffer. Serialisable so that a run can be checkpointed and resumed with its data;
/// a deserialised buffer is checked for consistent sizes before use.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "RawReplayBuffer")]
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    /// Number of valid transitions, at most `capacity`.
    len: usize,
    /// Slot the next push writes; once full, also the oldest transition.
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
}

/// The serialised shape of [`ReplayBuffer`], validated on the way in.
#[derive(serde::Deserialize)]
struct RawReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    act_dim: usize,
    len: usize,
    next: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    terminated: Vec<f32>,
}

impl TryFrom<RawReplayBuffer> for ReplayBuffer {
    type Error = ReplayError;

    fn try_from(r: RawReplayBuffer) -> Result<Self, ReplayError> {
        let bad = |msg: String| Err(ReplayError::Inconsistent(msg));
        if r.capacity == 0 || r.obs_dim == 0 || r.act_dim == 0 {
            return Err(ReplayError::ZeroSize { capacity: r.capacity, obs_dim: r.obs_dim, act_dim: r.act_dim });
        }
        if r.len > r.capacity || r.next >= r.capacity {
            return bad(format!("len {} / next {} out of range for capacity {}", r.len, r.next, r.capacity));
        }
        if r.len < r.capacity && r.next != r.len {
            return bad(format!("a buffer that is not full must have next == len, got next {} len {}", r.next, r.len));
        }
        let want = |dim: usize| r.capacity.checked_mul(dim);
        for (name, got, dim) in [
            ("obs", r.obs.len(), r.obs_dim),
            ("action", r.action.len(), r.act_dim),
            ("reward", r.reward.len(), 1),
            ("next_obs", r.next_obs.len(), r.obs_dim),
            ("terminated", r.terminated.len(), 1),
        ] {
            if want(dim) != Some(got) {
                return bad(format!("{name} has {got} floats, expected {} x {dim}", r.capacity));
            }
        }
        Ok(Self {
            capacity: r.capacity,
            obs_dim: r.obs_dim,
            act_dim: r.act_dim,
            len: r.len,
            next: r.next,
            obs: r.obs,
            action: r.action,
            reward: r.reward,
            next_obs: r.next_obs,
            terminated: r.terminated,
        })
    }
}

fn alloc_zeroed(capacity: usize, dim: usize) -> Result<Vec<f32>, ReplayError> {
    let too_large = ReplayError::TooLarge { capacity, dim };
    let n = capacity.checked_mul(dim).ok_or(too_large.clone())?;
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| too_large)?;
    v.resize(n, 0.0);
    Ok(v)
}

/// Copies row `i` of a flat `[rows x dim]` array onto the end of `out`.
#[inline]
fn push_row(out: &mut Vec<f32>, src: &[f32], i: usize, dim: usize) {
    out.extend_from_slice(&src[i * dim..(i + 1) * dim]);
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize, act_dim: usize) -> Result<Self, ReplayError> {
        if capacity == 0 || obs_dim == 0 || act_dim == 0 {
            return Err(ReplayError::ZeroSize { capacity, obs_dim, act_dim });
        }
        Ok(Self {
            capacity,
            obs_dim,
            act_dim,
            len: 0,
            next: 0,
            obs: alloc_zeroed(capacity, obs_dim)?,
            action: alloc_zeroed(capacity, act_dim)?,
            reward: alloc_zeroed(capacity, 1)?,
            next_obs: alloc_zeroed(capacity, obs_dim)?,
            terminated: alloc_zeroed(capacity, 1)?,
        })
    }

    /// Stores a transition, overwriting the oldest one once the buffer is full.
    ///
    /// `terminated` must be the env's `terminated`, not `terminated || truncated`.
    ///
    /// # Panics
    /// If `obs`, `action` or `next_obs` has the wrong length: that is a bug in the caller, and
    /// storing a misaligned row would silently corrupt every later batch.
    pub fn push(&mut self, obs: &[f32], action: &[f32], reward: f32, next_obs: &[f32], terminated: bool) {
        assert_eq!(obs.len(), self.obs_dim, "replay push: obs length vs obs_dim");
        assert_eq!(action.len(), self.act_dim, "replay push: action length vs act_dim");
        assert_eq!(next_obs.len(), self.obs_dim, "replay push: next_obs length vs obs_dim");
        let i = self.next;
        let (od, ad) = (self.obs_dim, self.act_dim);
        self.obs[i * od..(i + 1) * od].copy_from_slice(obs);
        self.action[i * ad..(i + 1) * ad].copy_from_slice(action);
        self.reward[i] = reward;
        self.next_obs[i * od..(i + 1) * od].copy_from_slice(next_obs);
        self.terminated[i] = if terminated { 1.0 } else { 0.0 };
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    pub fn is_full(&self) -> bool {
        self.len == self.capacity
    }
    /// Slot the next push writes; once full, also the oldest transition's slot.
    pub fn next_slot(&self) -> usize {
        self.next
    }
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Forgets every transition but keeps the storage.
    pub fn clear(&mut self) {
        self.len = 0;
        self.next = 0;
    }

    /// The `i`-th stored transition in insertion order, 0 being the oldest still held.
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn get(&self, i: usize) -> Transition<'_> {
        assert!(i < self.len, "replay get: index {i} out of range for len {}", self.len);
        let slot = if self.len == self.capacity { (self.next + i) % self.capacity } else { i };
        self.slot(slot)
    }

    fn slot(&self, s: usize) -> Transition<'_> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        Transition {
            obs: &self.obs[s * od..(s + 1) * od],
            action: &self.action[s * ad..(s + 1) * ad],
            reward: self.reward[s],
            next_obs: &self.next_obs[s * od..(s + 1) * od],
            terminated: self.terminated[s] != 0.0,
        }
    }

    /// Draws `batch_size` transitions uniformly with replacement into `out`.
    ///
    /// The draws depend only on `rng` and `len()`, so a seeded generator reproduces the batch.
    /// `out`'s vectors are cleared and refilled, which reuses their capacity: once a batch of
    /// this size has been drawn, later draws do not allocate.
    ///
    /// # Panics
    /// If the buffer is empty and `batch_size > 0`: there is nothing to draw from, and a
    /// silently empty batch would make the training step meaningless.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R, batch_size: usize, out: &mut Batch) {
        assert!(
            batch_size == 0 || self.len > 0,
            "replay sample: cannot draw {batch_size} transitions from an empty buffer"
        );
        let (od, ad) = (self.obs_dim, self.act_dim);
        out.obs.clear();
        out.action.clear();
        out.reward.clear();
        out.next_obs.clear();
        out.terminated.clear();
        out.obs.reserve(batch_size * od);
        out.action.reserve(batch_size * ad);
        out.reward.reserve(batch_size);
        out.next_obs.reserve(batch_size * od);
        out.terminated.reserve(batch_size);
        for _ in 0..batch_size {
            // Slots 0..len are exactly the stored ones whether or not the ring has wrapped.
            let s = rng.random_range(0..self.len);
            push_row(&mut out.obs, &self.obs, s, od);
            push_row(&mut out.action, &self.action, s, ad);
            out.reward.push(self.reward[s]);
            push_row(&mut out.next_obs, &self.next_obs, s, od);
            out.terminated.push(self.terminated[s]);
        }
        out.size = batch_size;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A buffer whose transition `k` carries `k` in every field, so a sample reveals its index.
    fn numbered(capacity: usize, n: usize) -> ReplayBuffer {
        let mut rb = ReplayBuffer::new(capacity, 2, 1).unwrap();
        for k in 0..n {
            let x = k as f32;
            rb.push(&[x, x + 0.5], &[-x], x, &[x + 1.0, x + 1.5], k % 3 == 0);
        }
        rb
    }

    #[test]
    fn new_refuses_zero_sizes_and_absurd_sizes() {
        assert!(matches!(ReplayBuffer::new(0, 3, 1), Err(ReplayError::ZeroSize { .. })));
        assert!(ReplayBuffer::new(10, 0, 1).is_err());
        assert!(ReplayBuffer::new(10, 3, 0).is_err());
        assert!(matches!(ReplayBuffer::new(usize::MAX / 2, 3, 1), Err(ReplayError::TooLarge { .. })));
        let rb = ReplayBuffer::new(5, 3, 2).unwrap();
        assert_eq!((rb.capacity(), rb.obs_dim(), rb.act_dim(), rb.len()), (5, 3, 2, 0));
        assert!(rb.is_empty());
    }

    #[test]
    fn storage_is_preallocated() {
        let rb = ReplayBuffer::new(200_000, 11, 3).unwrap();
        assert_eq!(rb.obs.len(), 200_000 * 11);
        assert_eq!(rb.next_obs.len(), 200_000 * 11);
        assert_eq!(rb.action.len(), 200_000 * 3);
        assert_eq!(rb.reward.len(), 200_000);
        assert_eq!(rb.terminated.len(), 200_000);
    }

    #[test]
    fn ring_overwrites_oldest_in_order() {
        let rb = numbered(4, 3);
        assert_eq!(rb.len(), 3);
        assert!(!rb.is_full());
        let order: Vec<f32> = (0..rb.len()).map(|i| rb.get(i).reward).collect();
        assert_eq!(order, vec![0.0, 1.0, 2.0]);

        let rb = numbered(4, 10);
        assert_eq!(rb.len(), 4);
        assert!(rb.is_full());
        let order: Vec<f32> = (0..rb.len()).map(|i| rb.get(i).reward).collect();
        assert_eq!(order, vec![6.0, 7.0, 8.0, 9.0]);
        let t = rb.get(0);
        assert_eq!(t.obs, &[6.0, 6.5]);
        assert_eq!(t.action, &[-6.0]);
        assert_eq!(t.next_obs, &[7.0, 7.5]);
        assert!(t.terminated, "6 % 3 == 0");
        assert!(!rb.get(1).terminated);
    }

    #[test]
    fn only_terminated_is_stored() {
        // A time-limit cut is pushed with terminated = false and must come back as 0.0.
        let mut rb = ReplayBuffer::new(2, 1, 1).unwrap();
        rb.push(&[0.0], &[0.0], 0.0, &[1.0], false);
        rb.push(&[1.0], &[0.0], 0.0, &[2.0], true);
        let mut batch = Batch::default();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        rb.sample(&mut rng, 200, &mut batch);
        for i in 0..batch.size {
            let expected = if batch.obs[i] == 1.0 { 1.0 } else { 0.0 };
            assert_eq!(batch.terminated[i], expected);
        }
        assert!(batch.terminated.contains(&0.0) && batch.terminated.contains(&1.0));
    }

    #[test]
    fn sample_rows_are_whole_transitions() {
        let rb = numbered(8, 20);
        let mut batch = Batch::default();
        rb.sample(&mut ChaCha8Rng::seed_from_u64(3), 64, &mut batch);
        assert_eq!(batch.size, 64);
        assert_eq!(batch.obs.len(), 128);
        assert_eq!(batch.action.len(), 64);
        assert_eq!(batch.next_obs.len(), 128);
        for i in 0..64 {
            let k = batch.reward[i];
            assert!((12.0..20.0).contains(&k), "only the last 8 remain: {k}");
            assert_eq!(&batch.obs[2 * i..2 * i + 2], &[k, k + 0.5]);
            assert_eq!(batch.action[i], -k);
            assert_eq!(&batch.next_obs[2 * i..2 * i + 2], &[k + 1.0, k + 1.5]);
            let term = if matches!(k as usize % 3, 0) { 1.0 } else { 0.0 };
            assert_eq!(batch.terminated[i], term);
        }
    }

    #[test]
    fn partly_filled_buffer_samples_only_stored_slots() {
        // Unused slots are zeros, which look like transition 0; the obs of transition 0 is
        // [0.0, 0.5] while a zero slot would give [0.0, 0.0].
        let rb = numbered(10, 3);
        let mut batch = Batch::default();
        rb.sample(&mut ChaCha8Rng::seed_from_u64(5), 300, &mut batch);
        for i in 0..batch.size {
            let k = batch.reward[i];
            assert!([0.0, 1.0, 2.0].contains(&k), "{k}");
            assert_eq!(batch.obs[2 * i + 1], k + 0.5);
        }
        for k in [0.0, 1.0, 2.0] {
            assert!(batch.reward.contains(&k));
        }
    }

    #[test]
    fn sampling_is_seeded_deterministic() {
        let rb = numbered(100, 100);
        let draw = |seed: u64| {
            let mut b = Batch::default();
            rb.sample(&mut ChaCha8Rng::seed_from_u64(seed), 50, &mut b);
            b.reward
        };
        assert_eq!(draw(11), draw(11));
        assert_ne!(draw(11), draw(12));
    }

    #[test]
    fn sampling_covers_all_indices_uniformly() {
        let n = 20;
        let rb = numbered(n, 37); // wrapped: holds 17..37
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut batch = Batch::default();
        let mut counts = vec![0usize; n];
        let draws = 200;
        let batch_size = 500;
        for _ in 0..draws {
            rb.sample(&mut rng, batch_size, &mut batch);
            for &r in &batch.reward {
                counts[r as usize - 17] += 1;
            }
        }
        let total = (draws * batch_size) as f64;
        let expected = total / n as f64;
        let chi2: f64 = counts.iter().map(|&c| (c as f64 - expected).powi(2) / expected).sum();
        // 19 degrees of freedom: P(chi2 > 50) is about 1e-4; a biased sampler (e.g. never the
        // last slot, or only the first half) gives thousands.
        assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
        assert!(chi2 < 50.0, "chi2 = {chi2}, counts {counts:?}");
    }

    #[test]
    fn batch_buffers_are_reused() {
        let rb = numbered(16, 16);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut batch = Batch::default();
        rb.sample(&mut rng, 32, &mut batch);
        let ptrs = (
            batch.obs.as_ptr(),
            batch.action.as_ptr(),
            batch.reward.as_ptr(),
            batch.next_obs.as_ptr(),
            batch.terminated.as_ptr(),
        );
        let caps = (batch.obs.capacity(), batch.reward.capacity());
        let first = batch.reward.clone();
        rb.sample(&mut rng, 32, &mut batch);
        assert_ne!(first, batch.reward, "second draw should differ");
        assert_eq!(
            ptrs,
            (
                batch.obs.as_ptr(),
                batch.action.as_ptr(),
                batch.reward.as_ptr(),
                batch.next_obs.as_ptr(),
                batch.terminated.as_ptr(),
            )
        );
        assert_eq!(caps, (batch.obs.capacity(), batch.reward.capacity()));
        // A smaller batch also reuses the storage and reports its own size.
        rb.sample(&mut rng, 8, &mut batch);
        assert_eq!(batch.size, 8);
        assert_eq!(batch.reward.len(), 8);
        assert_eq!(batch.obs.as_ptr(), ptrs.0);
    }

    #[test]
    #[should_panic(expected = "empty buffer")]
    fn sampling_an_empty_buffer_panics_with_a_message() {
        let rb = ReplayBuffer::new(4, 1, 1).unwrap();
        rb.sample(&mut ChaCha8Rng::seed_from_u64(0), 1, &mut Batch::default());
    }

    #[test]
    #[should_panic(expected = "action length")]
    fn push_checks_lengths() {
        let mut rb = ReplayBuffer::new(4, 2, 1).unwrap();
        rb.push(&[0.0, 0.0], &[0.0, 0.0], 0.0, &[0.0, 0.0], false);
    }

    #[test]
    fn clear_keeps_storage() {
        let mut rb = numbered(4, 6);
        let p = rb.obs.as_ptr();
        rb.clear();
        assert!(rb.is_empty());
        rb.push(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false);
        assert_eq!(rb.get(0).reward, 9.0);
        assert_eq!(rb.obs.as_ptr(), p);
    }

    #[test]
    fn deserialisation_checks_consistency() {
        let rb = numbered(4, 6);
        let raw = |f: &dyn Fn(&mut RawReplayBuffer)| {
            let mut r = RawReplayBuffer {
                capacity: rb.capacity,
                obs_dim: rb.obs_dim,
                act_dim: rb.act_dim,
                len: rb.len,
                next: rb.next,
                obs: rb.obs.clone(),
                action: rb.action.clone(),
                reward: rb.reward.clone(),
                next_obs: rb.next_obs.clone(),
                terminated: rb.terminated.clone(),
            };
            f(&mut r);
            ReplayBuffer::try_from(r)
        };
        let back = raw(&|_| {}).unwrap();
        assert_eq!((0..4).map(|i| back.get(i).reward).collect::<Vec<_>>(), vec![2.0, 3.0, 4.0, 5.0]);
        assert!(raw(&|r| r.len = 5).is_err());
        assert!(raw(&|r| r.next = 4).is_err());
        assert!(raw(&|r| {
            r.len = 2;
            r.next = 3
        })
        .is_err());
        assert!(raw(&|r| {
            r.obs.pop();
        })
        .is_err());
        assert!(raw(&|r| r.capacity = 0).is_err());
    }
}
