//! What the bridge adds to a gymnasium step: Hopper-v5 stepped by gymnasium's own Python loop
//! against the same env stepped from Rust through [`gac_py::GymEnv`] (and through `Checked`), plus
//! the bare cost of one Rust-to-Python call.
//!
//! ```text
//! cargo run --release -p gac-py --features embed --example bridge_overhead [-- STEPS [ENV]]
//! ```
//!
//! Every variant takes the same zero action and resets on the same episode ends, so they do the
//! same simulation work; each is timed `REPEATS` times and the median is printed.

use std::ffi::CString;
use std::time::Instant;

use gac_core::env::{Checked, Env};
use gac_py::pyo3::prelude::*;
use gac_py::pyo3::types::PyDict;
use gac_py::GymEnv;

const REPEATS: usize = 5;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Microseconds per step of `steps` steps of gymnasium's own loop, in Python.
fn python_loop(id: &str, steps: usize) -> f64 {
    let code = format!(
        r#"
import time, gymnasium as gym, numpy as np
env = gym.make({id:?})
a = np.zeros(env.action_space.shape, dtype=np.float64)
env.reset(seed=0)
t = time.perf_counter()
for _ in range({steps}):
    obs, r, term, trunc, info = env.step(a)
    if term or trunc:
        env.reset()
us = (time.perf_counter() - t) / {steps} * 1e6
env.close()
"#
    );
    Python::attach(|py| {
        let vars = PyDict::new(py);
        py.run(&CString::new(code).unwrap(), Some(&vars), None).unwrap();
        vars.get_item("us").unwrap().unwrap().extract().unwrap()
    })
}

/// Microseconds per step through the bridge.
fn rust_loop(env: &mut dyn Env, steps: usize) -> f64 {
    let a = vec![0.0; env.action_space().dim()];
    env.reset(Some(0)).unwrap();
    let t = Instant::now();
    for _ in 0..steps {
        let s = env.step(&a).unwrap();
        if s.terminated || s.truncated {
            env.reset(None).unwrap();
        }
    }
    t.elapsed().as_secs_f64() / steps as f64 * 1e6
}

/// Microseconds per call of a Python function that does nothing, from Rust.
fn call_cost(calls: usize) -> f64 {
    let f: Py<PyAny> = Python::attach(|py| {
        let vars = PyDict::new(py);
        py.run(c"def f(x):\n    return x\n", Some(&vars), None).unwrap();
        vars.get_item("f").unwrap().unwrap().unbind()
    });
    let t = Instant::now();
    for i in 0..calls {
        // Attach per call from a detached thread, as the bridge does.
        Python::attach(|py| f.bind(py).call1((i,)).map(|_| ())).unwrap();
    }
    t.elapsed().as_secs_f64() / calls as f64 * 1e6
}

fn main() {
    gac_py::embed::reexec_if_wrong_libpython().unwrap_or_else(|e| panic!("{e}"));
    let interp = gac_py::setup().unwrap_or_else(|e| panic!("{e}"));
    let mut args = std::env::args().skip(1);
    let steps: usize = args.next().map_or(20_000, |s| s.parse().expect("STEPS is a number"));
    let id = args.next().unwrap_or_else(|| "Hopper-v5".into());
    println!("{id}, {steps} steps per timing, median of {REPEATS}; Python {} ({})", interp.version, interp.executable);

    let mut bare = GymEnv::make(&id).unwrap();
    let mut checked = Checked::new(GymEnv::make(&id).unwrap());
    rust_loop(&mut bare, 1000);
    python_loop(&id, 1000);
    let (mut py_loop, mut ours, mut ours_checked, mut ours_thread) = (vec![], vec![], vec![], vec![]);
    for _ in 0..REPEATS {
        py_loop.push(python_loop(&id, steps));
        ours.push(rust_loop(&mut bare, steps));
        ours_checked.push(rust_loop(&mut checked, steps));
        // The same env stepped from a thread that did not start Python (as in the tests).
        ours_thread.push(std::thread::scope(|s| s.spawn(|| rust_loop(&mut bare, steps)).join().unwrap()));
    }
    let call = median((0..REPEATS).map(|_| call_cost(100_000)).collect());
    let call_thread =
        median((0..REPEATS).map(|_| std::thread::scope(|s| s.spawn(|| call_cost(100_000)).join().unwrap())).collect());
    let (py_loop, ours, ours_checked, ours_thread) =
        (median(py_loop), median(ours), median(ours_checked), median(ours_thread));
    println!("| loop | us / step | vs gymnasium's loop |");
    println!("|---|---:|---:|");
    println!("| gymnasium, Python loop (gym.make: wrappers included) | {py_loop:.2} | 1.00x |");
    println!("| Rust through GymEnv (numpy in, numpy out) | {ours:.2} | {:.2}x |", ours / py_loop);
    println!(
        "| Rust through Checked<GymEnv> (the trainer's view) | {ours_checked:.2} | {:.2}x |",
        ours_checked / py_loop
    );
    println!(
        "| Rust through GymEnv, from another thread than Python's first | {ours_thread:.2} | {:.2}x |",
        ours_thread / py_loop
    );
    println!("| one Rust-to-Python call of `def f(x): return x` | {call:.3} | |");
    println!(
        "| the same call from another thread (plain `Python::attach`, no kept thread state) | {call_thread:.3} | |"
    );
    println!(
        "bridge overhead per step: {:.2} us ({:.1}% of gymnasium's step)",
        ours - py_loop,
        100.0 * (ours - py_loop) / py_loop
    );
}
