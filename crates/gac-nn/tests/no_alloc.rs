//! A warm forward + backward allocates nothing: buffers grow to the largest batch seen and are
//! reused. A counting global allocator around the second call proves it.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use gac_nn::gradcheck::test_values;
use gac_nn::{Activation, Gru, Mlp, Mode};
use rand::SeedableRng;

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);
/// Allocations made on threads that set this (the single-threaded test's own thread).
static ALLOCATIONS_HERE: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    static COUNT_HERE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    ALLOCATIONS.fetch_add(1, Ordering::SeqCst);
    if COUNT_HERE.try_with(|c| c.get()).unwrap_or(false) {
        ALLOCATIONS_HERE.fetch_add(1, Ordering::SeqCst);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The allocation counter is global: the tests of this binary take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn warm_forward_backward_does_not_allocate() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // One thread: the product kernels keep per-thread packing buffers, allocated once.
    gac_nn::par::set_threads(1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let (rows, steps, hidden) = (64, 3, 32);
    let mut critic = Mlp::<f32>::new("q", &[14, 64, 48, 1], Activation::LEAKY, Activation::Identity, &mut rng);
    let mut gru = Gru::<f32>::new("gru", 2 * hidden, hidden, &mut rng);
    let x: Vec<f32> = test_values(rows * 14, 1, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let seq: Vec<f32> = test_values(steps * rows * 2 * hidden, 2, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let dy = vec![0.1f32; rows];
    let dh = vec![0.1f32; steps * rows * hidden];
    let mut dx = vec![0.0f32; rows * 14];
    let mut dseq = vec![0.0f32; seq.len()];
    let mut run = |smaller: bool| {
        let r = if smaller { rows / 2 } else { rows };
        critic.forward(&x[..r * 14], r, Mode::Train);
        critic.backward(&dy[..r], Some(&mut dx[..r * 14]));
        gru.forward(&seq[..steps * r * 2 * hidden], steps, r, None, Mode::Train);
        gru.backward(&dh[..steps * r * hidden], Some(&mut dseq[..steps * r * 2 * hidden]), None);
    };
    run(false);
    // Everything runs on this thread, so only its allocations count: the test harness's threads
    // (reporting the other test, say) allocate meanwhile, which made a global count flaky.
    COUNT_HERE.with(|c| c.set(true));
    let before = ALLOCATIONS_HERE.load(Ordering::SeqCst);
    run(false);
    run(true);
    let after = ALLOCATIONS_HERE.load(Ordering::SeqCst);
    COUNT_HERE.with(|c| c.set(false));
    assert_eq!(after - before, 0, "warm forward+backward allocated {} times", after - before);
}

#[test]
fn warm_split_loops_do_not_allocate() {
    // Two threads: the element-wise loops split (the second part on the helper thread) with
    // their parts' states on the stack.
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let (rows, width) = (2000, 300);
    let mut y: Vec<f32> = test_values(rows * width, 3, -1.0, 1.0).into_iter().map(|v| v as f32).collect();
    let mut grad = vec![0.5f32; rows * width];
    let mut sums = vec![0.0f32; width];
    let mut copy = vec![0.0f32; rows * width];
    gac_nn::par::with_threads(2, || {
        assert!(gac_nn::par::parts(rows * width, 1) >= 2, "the loops must split");
        let mut run = || {
            Activation::LEAKY.apply(&mut y);
            Activation::Tanh.backward_in_place(&y, &mut grad);
            gac_nn::par::add_column_sums(&mut sums, &grad);
            gac_nn::par::copy(&mut copy, &y);
        };
        run();
        let before = ALLOCATIONS.load(Ordering::SeqCst);
        run();
        run();
        let after = ALLOCATIONS.load(Ordering::SeqCst);
        assert_eq!(after - before, 0, "warm split loops allocated {} times", after - before);
    });
}
