//! Trains GAC (or TD3, or SAC) on a gymnasium MuJoCo task through the Python bridge, or on a pure-Rust
//! environment.
//!
//! ```text
//! cargo run --release --example hopper                       # GAC, fast preset, Hopper-v5, 1M steps
//! cargo run --release --example hopper -- --env InvertedPendulum-v5 --steps 30000 --warmup 2000
//! cargo run --release --example hopper -- --algo td3 --env Walker2d-v5 --seed 3
//! cargo run --release --example hopper -- --env Pendulum-v1 --steps 20000   # no Python at all
//! cargo run --release --example hopper -- --resume --out runs/Hopper-v5-gac-0
//! cargo run --release --example hopper -- --help
//! ```
//!
//! The first run with a gymnasium env provisions the project's Python environment: a venv at
//! `<repo>/.venv` (or `$GAC_VENV`), made with the Python this binary is linked against, with
//! pinned `gymnasium[mujoco]`, `mujoco` and `numpy` (`gac_py::provision`). Later runs find it.
//!
//! Output under `--out` (default `runs/<env>-<algo>-<seed>`): `config.toml`, `progress.csv`,
//! `curve.png` (redrawn after each evaluation) and `checkpoint.safetensors` (after each
//! evaluation, on Ctrl-C and at the end). Ctrl-C stops at the end of the current episode, saves
//! and exits with status 130; `--resume` continues bit-identically. An agent that diverges (a
//! non-finite action, or at an evaluation a non-finite tensor) stops with `DIVERGED` under `--out`
//! and exit status 3. Everything lives in `gac_py::runner`.

fn main() -> std::process::ExitCode {
    gac_py::runner::main()
}
