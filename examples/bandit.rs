//! Proposition 1 of the paper, run and drawn: on the x-armed bandit of its proof sketch, a policy
//! started at the local mode stays there under a local (deterministic policy-gradient) method,
//! TD3, while GAC moves its probability mass to the global mode.
//!
//! ```text
//! cargo run --release --example bandit -- --out runs/bandit
//! cargo run --release --example bandit -- --seeds 3 --iqn --mirrored
//! ```
//!
//! Every run starts at the local mode exactly as the tests do (`crates/gac-core/tests/gac.rs`:
//! `bandit_config`, `init_actor_at`, `train_bandit`; `crates/gac-core/tests/td3.rs`:
//! `bandit_td3`, `init_actor_bias_to`), with the same configs, warm-up and iteration counts, so
//! the final numbers printed here are the ones those tests assert on. The probes of the policy
//! taken during training (for the figures) draw their own taus and do not touch the agents'
//! random streams, so they change nothing in the runs.
//!
//! Output: a table of where each run ends (also written to `<out>/runs.csv`, one row per run), a
//! summary line per algorithm, and PNGs under `--out`:
//! `<env>_<algo>_evolution.png` (the reward r(a) with the policy's sample histogram at several
//! iterations, seed 0, like the paper's policy-evolution figures) and `<env>_learning_curve.png`
//! (the policy's mean reward against iteration, mean and min-max band over seeds).

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use clap::Parser;
use gac::core::actor::{Actor, SampleScratch};
use gac::core::agent::Agent;
use gac::core::config::{ActorKind, GacConfig, Td3Config, TrainConfig};
use gac::core::envs::{self, Bandit, BanditConfig};
use gac::core::gac::Gac;
use gac::core::replay::ReplayBuffer;
use gac::core::td3::Td3;
use gac::core::trainer::Trainer;
use indicatif::{ProgressBar, ProgressStyle};
use plotters::coord::Shift;
use plotters::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Proposition 1: GAC vs TD3 on the x-armed bandit, started at the local mode.
#[derive(Parser, Debug)]
#[command(name = "bandit")]
struct Args {
    /// Directory for the PNG figures (created if missing).
    #[arg(long, default_value = "runs/bandit")]
    out: PathBuf,
    /// Seeds per algorithm (0..N).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
    seeds: u64,
    /// Also train GAC with the non-autoregressive IQN actor.
    #[arg(long)]
    iqn: bool,
    /// Also run everything on the mirrored bandit (global mode on the other side of the local one).
    #[arg(long)]
    mirrored: bool,
    /// GAC: uniform-random warm-up transitions before learning (tests/gac.rs: 500).
    #[arg(long, default_value_t = 500)]
    gac_warmup: usize,
    /// GAC: iterations, one environment step and one update each (tests/gac.rs: 600).
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    gac_iters: u64,
    /// TD3: environment steps, one update each, no warm-up (tests/td3.rs: 3000).
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u64).range(1..=10_000_000))]
    td3_steps: u64,
    /// Iterations at which seed 0's policy is drawn in the evolution figures (the end is always
    /// added; iterations past a run's end are skipped for that run).
    #[arg(long, value_delimiter = ',', default_value = "0,50,150,300")]
    snapshots: Vec<u64>,
    /// Learning curves: probe the policy every this many iterations.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    curve_every: u64,
    /// Policy samples per learning-curve probe and per snapshot histogram.
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    probe_samples: u64,
    /// Fraction of the final policy's samples in the global interval that counts as "global"
    /// (tests/gac.rs asserts 0.8).
    #[arg(long, default_value_t = 0.8, value_parser = parse_fraction)]
    threshold: f64,
    /// Runs trained at once, one thread each (0: one per core).
    #[arg(long, default_value_t = 0)]
    jobs: usize,
}

fn parse_fraction(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|e| format!("`{s}` is not a number: {e}"))?;
    if (0.0..=1.0).contains(&v) && v > 0.0 {
        Ok(v)
    } else {
        Err(format!("must lie in (0, 1], got {v}"))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Algo {
    Gac,
    GacIqn,
    Td3,
}

impl Algo {
    /// Name in the table and summary.
    fn label(self) -> &'static str {
        match self {
            Algo::Gac => "GAC",
            Algo::GacIqn => "GAC-IQN",
            Algo::Td3 => "TD3",
        }
    }
    /// Longer name for figure titles.
    fn title(self) -> &'static str {
        match self {
            Algo::Gac => "GAC (AIQN actor)",
            Algo::GacIqn => "GAC (IQN actor)",
            Algo::Td3 => "TD3 (deterministic actor)",
        }
    }
    fn file_stem(self) -> &'static str {
        match self {
            Algo::Gac => "gac",
            Algo::GacIqn => "gac-iqn",
            Algo::Td3 => "td3",
        }
    }
    fn colour(self) -> RGBColor {
        match self {
            Algo::Gac => RGBColor(31, 119, 180),
            Algo::GacIqn => RGBColor(44, 160, 44),
            Algo::Td3 => RGBColor(214, 39, 40),
        }
    }
}

/// The default bandit or the mirrored one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Which {
    Plain,
    Mirrored,
}

impl Which {
    fn config(self) -> BanditConfig {
        match self {
            Which::Plain => BanditConfig::default(),
            Which::Mirrored => BanditConfig::mirrored(),
        }
    }
    /// The id `envs::make` knows.
    fn env_id(self) -> &'static str {
        match self {
            Which::Plain => "Bandit-v0",
            Which::Mirrored => "BanditMirrored-v0",
        }
    }
    fn file_stem(self) -> &'static str {
        match self {
            Which::Plain => "bandit",
            Which::Mirrored => "bandit-mirrored",
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct Job {
    which: Which,
    algo: Algo,
    seed: u64,
}

/// What one run leaves: its learning curve, seed 0's snapshots, and where it ends.
struct RunResult {
    job: Job,
    /// (iterations done, mean reward of the policy's samples).
    curve: Vec<(u64, f64)>,
    /// (iterations done, policy samples); filled for seed 0 only.
    snapshots: Vec<(u64, Vec<f32>)>,
    iterations: u64,
    final_mean_action: f64,
    final_mean_reward: f64,
    global_fraction: f64,
    local_fraction: f64,
    elapsed: Duration,
}

/// Where the probes of the policy are taken.
struct Schedule {
    curve_every: u64,
    snapshots: Vec<u64>,
    probe_samples: usize,
}

impl Schedule {
    fn wants_curve(&self, it: u64, end: u64) -> bool {
        // `checked_rem` rather than `is_multiple_of`, which needs Rust 1.87 (the workspace says 1.85).
        it.checked_rem(self.curve_every) == Some(0) || it == end
    }
    fn wants_snapshot(&self, it: u64, end: u64, seed: u64) -> bool {
        seed == 0 && (it == end || self.snapshots.contains(&it))
    }
}

/// tests/gac.rs `bandit_config`: small networks for one-state bandits, gamma 0, a fast delayed
/// actor.
fn bandit_config(actor: ActorKind) -> GacConfig {
    GacConfig {
        actor,
        actor_hidden: 32,
        iqn_hidden: 32,
        cosine_features: 16,
        critic_hidden: vec![64, 64],
        samples: 16,
        uniform_samples: 16,
        batch_size: 32,
        actor_lr: 1e-3,
        gamma: 0.0,
        exploration_noise: 0.02,
        polyak: 0.05,
        ..GacConfig::default()
    }
}

/// tests/td3.rs `bandit_td3`: TD3 from a constant policy at `start`, no uniform warm-up, actor
/// rate 1e-4 (see that test for why).
fn bandit_td3(which: Which, start: f32, seed: u64, steps: u64) -> Result<Trainer<Td3>, String> {
    let cfg = Td3Config {
        actor_hidden: vec![32, 32],
        critic_hidden: vec![64, 64],
        batch_size: 64,
        gamma: 0.0,
        actor_lr: 1e-4,
        critic_lr: 1e-3,
        exploration_noise: 0.02,
        ..Td3Config::default()
    };
    let train = TrainConfig {
        seed,
        total_steps: steps,
        warmup_steps: 0,
        replay_capacity: 10_000,
        eval_every: 0,
        ..TrainConfig::default()
    };
    let env = || envs::make(which.env_id()).map_err(|e| e.to_string());
    let mut agent = Td3::new(1, 1, &cfg, seed);
    agent.init_actor_bias_to(&[start]);
    Trainer::new(agent, env()?, env()?, train).map_err(|e| e.to_string())
}

/// `n` samples of a GAC actor at the bandit's one state, with taus from `rng` rather than the
/// agent's own prediction stream, so that probing does not change what the run later predicts.
fn probe_actor(actor: &Actor<f32>, scratch: &mut SampleScratch<f32>, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let taus: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    let mut out = vec![0.0f32; n];
    actor.sample(scratch, &vec![1.0f32; n], n, 1, &taus, &mut out);
    out
}

/// tests/gac.rs `policy_samples`: `n` stochastic predictions of the agent at the one state.
fn policy_samples(agent: &mut dyn Agent, n: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; n * agent.act_dim()];
    agent.predict(&vec![1.0f32; n], n, false, &mut out);
    out
}

fn mean_reward(bandit: &Bandit, samples: &[f32]) -> f64 {
    samples.iter().map(|&a| bandit.reward(f64::from(a))).sum::<f64>() / samples.len() as f64
}

fn fraction_in(samples: &[f32], (lo, hi): (f64, f64)) -> f64 {
    samples.iter().filter(|&&a| (lo..=hi).contains(&f64::from(a))).count() as f64 / samples.len() as f64
}

/// Final measurement: 1000 policy samples, as the tests take.
const FINAL_SAMPLES: usize = 1000;

fn run_gac(job: Job, kind: ActorKind, warmup: usize, iters: u64, sched: &Schedule) -> Result<RunResult, String> {
    let start_time = Instant::now();
    let bandit = Bandit::new(job.which.config()).map_err(|e| e.to_string())?;
    let mut agent = Gac::new(1, 1, &bandit_config(kind), job.seed, 1);
    agent.init_actor_at(&[bandit.local_mode() as f32]);
    // The test's start check, which also advances the prediction stream exactly as it does.
    let start = policy_samples(&mut agent, 500);
    if !start.iter().all(|&a| (f64::from(a) - bandit.local_mode()).abs() < 1e-3) {
        return Err(format!("{} seed {}: the policy does not start at the local mode", job.algo.label(), job.seed));
    }
    // tests/gac.rs `train_bandit`.
    let reward = |a: &[f32]| bandit.reward(f64::from(a[0])) as f32;
    let mut replay = ReplayBuffer::new(10_000, 1, 1).map_err(|e| e.to_string())?;
    let mut rng = ChaCha8Rng::seed_from_u64(job.seed ^ 0xBAD);
    for _ in 0..warmup {
        let a = [rng.random_range(-1.0f32..1.0)];
        replay.push(&[1.0], &a, reward(&a), &[1.0], true);
    }
    let mut probe_rng = ChaCha8Rng::seed_from_u64(job.seed ^ 0x9E37_79B9);
    let mut scratch = SampleScratch::default();
    let (mut curve, mut snapshots) = (Vec::new(), Vec::new());
    let mut probe = |agent: &Gac, it: u64| {
        if sched.wants_curve(it, iters) || sched.wants_snapshot(it, iters, job.seed) {
            let s = probe_actor(&agent.actor, &mut scratch, sched.probe_samples, &mut probe_rng);
            if sched.wants_curve(it, iters) {
                curve.push((it, mean_reward(&bandit, &s)));
            }
            if sched.wants_snapshot(it, iters, job.seed) {
                snapshots.push((it, s));
            }
        }
    };
    let mut a = [0.0f32];
    for step in 0..iters {
        probe(&agent, step);
        agent.explore(&[1.0], step, &mut a);
        replay.push(&[1.0], &a, reward(&a), &[1.0], true);
        agent.update(&replay);
    }
    probe(&agent, iters);
    let samples = policy_samples(&mut agent, FINAL_SAMPLES);
    Ok(finish(job, &bandit, curve, snapshots, iters, &samples, start_time))
}

fn run_td3(job: Job, steps: u64, sched: &Schedule) -> Result<RunResult, String> {
    let start_time = Instant::now();
    let bandit = Bandit::new(job.which.config()).map_err(|e| e.to_string())?;
    let mut t = bandit_td3(job.which, bandit.local_mode() as f32, job.seed, steps)?;
    // TD3's policy is deterministic: every "sample" is the actor's action.
    let start = policy_samples(&mut t.agent, 1);
    if f64::from(start[0]) != bandit.local_mode() {
        return Err(format!("TD3 seed {}: the policy starts at {} rather than the local mode", job.seed, start[0]));
    }
    let (mut curve, mut snapshots) = (Vec::new(), Vec::new());
    let mut stops: Vec<u64> = (0..=steps).filter(|&it| sched.wants_curve(it, steps)).collect();
    stops.extend(sched.snapshots.iter().copied().filter(|&it| it <= steps));
    stops.sort_unstable();
    stops.dedup();
    for it in stops {
        // One update per environment step and no warm-up: steps done = iterations done.
        t.run(it, &mut |_| ControlFlow::Continue(())).map_err(|e| e.to_string())?;
        let s = policy_samples(
            &mut t.agent,
            if sched.wants_snapshot(it, steps, job.seed) { sched.probe_samples } else { 1 },
        );
        if sched.wants_curve(it, steps) {
            curve.push((it, mean_reward(&bandit, &s)));
        }
        if sched.wants_snapshot(it, steps, job.seed) {
            snapshots.push((it, s));
        }
    }
    debug_assert_eq!(t.agent.iterations(), steps);
    let samples = policy_samples(&mut t.agent, FINAL_SAMPLES);
    Ok(finish(job, &bandit, curve, snapshots, steps, &samples, start_time))
}

fn finish(
    job: Job,
    bandit: &Bandit,
    curve: Vec<(u64, f64)>,
    snapshots: Vec<(u64, Vec<f32>)>,
    iterations: u64,
    samples: &[f32],
    start_time: Instant,
) -> RunResult {
    RunResult {
        job,
        curve,
        snapshots,
        iterations,
        final_mean_action: samples.iter().map(|&a| f64::from(a)).sum::<f64>() / samples.len() as f64,
        final_mean_reward: mean_reward(bandit, samples),
        global_fraction: fraction_in(samples, bandit.global_interval()),
        local_fraction: fraction_in(samples, bandit.local_interval()),
        elapsed: start_time.elapsed(),
    }
}

fn verdict(r: &RunResult, threshold: f64) -> &'static str {
    if r.global_fraction >= threshold {
        "global"
    } else if r.local_fraction >= threshold {
        "local"
    } else {
        "mixed"
    }
}

// ---------------------------------------------------------------------------------------------
// Figures.

type PlotResult = Result<(), Box<dyn std::error::Error>>;

const FONT: &str = gac_py::plot_font::FAMILY;
const GLOBAL_SHADE: RGBColor = RGBColor(255, 236, 179);
const LOCAL_SHADE: RGBColor = RGBColor(225, 225, 225);

/// One panel: shaded intervals, the reward curve (left axis), the policy's sample histogram
/// (right axis: fraction of the samples per bin).
fn evolution_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    bandit: &Bandit,
    algo: Algo,
    it: u64,
    samples: &[f32],
    legend: bool,
) -> PlotResult {
    let (lo, hi) = (bandit.config().low, bandit.config().high);
    let (g0, g1) = bandit.global_interval();
    let (l0, l1) = bandit.local_interval();
    let mean = samples.iter().map(|&a| f64::from(a)).sum::<f64>() / samples.len() as f64;
    let caption = format!(
        "iteration {it}: mean action {mean:+.3}, {:.0}% of samples in the global interval",
        100.0 * fraction_in(samples, (g0, g1))
    );
    let mut chart = ChartBuilder::on(area)
        .caption(caption, (FONT, 17))
        .margin(6)
        .x_label_area_size(34)
        .y_label_area_size(52)
        .right_y_label_area_size(52)
        .build_cartesian_2d(lo..hi, 0.0..1.0)?
        .set_secondary_coord(lo..hi, 0.0..1.0);
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("action a")
        .y_desc("reward r(a)")
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .draw()?;
    chart
        .configure_secondary_axes()
        .y_desc("fraction of samples per bin")
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .draw()?;
    chart
        .draw_series(std::iter::once(Rectangle::new([(g0, 0.0), (g1, 1.0)], GLOBAL_SHADE.filled())))?
        .label("global interval")
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 18, y + 6)], GLOBAL_SHADE.filled()));
    chart
        .draw_series(std::iter::once(Rectangle::new([(l0, 0.0), (l1, 1.0)], LOCAL_SHADE.filled())))?
        .label("local interval")
        .legend(|(x, y)| Rectangle::new([(x, y - 6), (x + 18, y + 6)], LOCAL_SHADE.filled()));
    // Histogram: 101 bins over the box; samples outside it (none: actions are in [-1, 1]) dropped.
    // An odd count centres a bin on the local mode 0.
    let bins = 101usize;
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0usize; bins];
    for &a in samples {
        let a = f64::from(a);
        if (lo..=hi).contains(&a) {
            counts[(((a - lo) / width) as usize).min(bins - 1)] += 1;
        }
    }
    let n = samples.len() as f64;
    let colour = algo.colour();
    chart
        .draw_secondary_series(counts.iter().enumerate().filter(|(_, &c)| c > 0).map(|(i, &c)| {
            let x0 = lo + i as f64 * width;
            Rectangle::new([(x0, 0.0), (x0 + width, c as f64 / n)], colour.mix(0.75).filled())
        }))?
        .label(if algo == Algo::Td3 {
            "policy (deterministic: all mass on one action)".to_string()
        } else {
            format!("policy samples ({} draws)", samples.len())
        })
        .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 18, y + 6)], colour.mix(0.75).filled()));
    let steps = 800;
    chart
        .draw_series(LineSeries::new(
            (0..=steps).map(|i| {
                let a = lo + (hi - lo) * i as f64 / steps as f64;
                (a, bandit.reward(a))
            }),
            BLACK.stroke_width(2),
        ))?
        .label("reward r(a)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLACK.stroke_width(2)));
    if legend {
        chart
            .configure_series_labels()
            // On the side away from the global hump, so that the legend hides no reward.
            .position(if bandit.global_mode() > bandit.local_mode() {
                SeriesLabelPosition::UpperLeft
            } else {
                SeriesLabelPosition::UpperRight
            })
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FONT, 13))
            .draw()?;
    }
    Ok(())
}

fn evolution_figure(path: &Path, bandit: &Bandit, run: &RunResult) -> PlotResult {
    let panels = run.snapshots.len();
    gac_py::plot_font::register();
    let root = BitMapBackend::new(path, (960, 70 + 230 * panels as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let title = format!(
        "{} on {}, seed {}: policy evolution from the local mode",
        run.job.algo.title(),
        run.job.which.env_id(),
        run.job.seed
    );
    let body = root.titled(&title, (FONT, 24))?;
    for (i, (area, (it, samples))) in body.split_evenly((panels, 1)).iter().zip(&run.snapshots).enumerate() {
        evolution_panel(area, bandit, run.job.algo, *it, samples, i == 0)?;
    }
    root.present()?;
    Ok(())
}

fn learning_curve_figure(
    path: &Path,
    bandit: &Bandit,
    which: Which,
    runs: &[&RunResult],
    algos: &[Algo],
    threshold: f64,
) -> PlotResult {
    let x_max = runs.iter().map(|r| r.iterations).max().unwrap_or(1) as f64;
    gac_py::plot_font::register();
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let eps = bandit.config().eps;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{}: mean reward of the policy, started at the local mode (mean, min-max over seeds)",
                which.env_id()
            ),
            (FONT, 20),
        )
        .margin(12)
        .margin_right(30)
        .x_label_area_size(44)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, 0.0..1.0)?;
    chart
        .configure_mesh()
        .light_line_style(BLACK.mix(0.05))
        .bold_line_style(BLACK.mix(0.12))
        .x_desc("iteration (one environment step and one update each)")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc("E[r(a)], a ~ policy")
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 16))
        .draw()?;
    for (level, name) in [(1.0 - eps, "global peak 1 - eps"), (eps, "local peak eps")] {
        chart
            .draw_series(DashedLineSeries::new([(0.0, level), (x_max, level)], 8, 6, BLACK.mix(0.6).stroke_width(1)))?
            .label(format!("{name} = {level:.2}"))
            .legend(|(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new([(0, 0), (7, 0)], BLACK.mix(0.6).stroke_width(2))
                    + PathElement::new([(11, 0), (18, 0)], BLACK.mix(0.6).stroke_width(2))
            });
    }
    for &algo in algos {
        let group: Vec<&&RunResult> = runs.iter().filter(|r| r.job.algo == algo).collect();
        let Some(first) = group.first() else { continue };
        // All runs of one algorithm are probed at the same iterations.
        let stats: Vec<(f64, f64, f64, f64)> = (0..first.curve.len())
            .map(|k| {
                let ys: Vec<f64> = group.iter().map(|r| r.curve[k].1).collect();
                let mean = ys.iter().sum::<f64>() / ys.len() as f64;
                let min = ys.iter().copied().fold(f64::INFINITY, f64::min);
                let max = ys.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                (first.curve[k].0 as f64, mean, min, max)
            })
            .collect();
        let colour = algo.colour();
        let band: Vec<(f64, f64)> =
            stats.iter().map(|s| (s.0, s.3)).chain(stats.iter().rev().map(|s| (s.0, s.2))).collect();
        chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.18).filled())))?;
        let reached = group.iter().filter(|r| verdict(r, threshold) == "global").count();
        chart
            .draw_series(LineSeries::new(stats.iter().map(|s| (s.0, s.1)), colour.stroke_width(3)))?
            .label(format!(
                "{}: {reached}/{} seeds end at the global mode ({} iterations)",
                algo.title(),
                group.len(),
                first.iterations
            ))
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], colour.filled()));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::MiddleRight)
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK.mix(0.4))
        .label_font((FONT, 14))
        .draw()?;
    root.present()?;
    Ok(())
}

// ---------------------------------------------------------------------------------------------

fn main() -> ExitCode {
    let args = Args::parse();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args) -> Result<(), String> {
    std::fs::create_dir_all(&args.out).map_err(|e| format!("cannot create --out {}: {e}", args.out.display()))?;
    let mut algos = vec![Algo::Gac];
    if args.iqn {
        algos.push(Algo::GacIqn);
    }
    algos.push(Algo::Td3);
    let mut bandits = vec![Which::Plain];
    if args.mirrored {
        bandits.push(Which::Mirrored);
    }
    let jobs: Vec<Job> = bandits
        .iter()
        .flat_map(|&which| {
            algos.iter().flat_map(move |&algo| (0..args.seeds).map(move |seed| Job { which, algo, seed }))
        })
        .collect();
    let sched = Schedule {
        curve_every: args.curve_every,
        snapshots: args.snapshots.clone(),
        probe_samples: args.probe_samples as usize,
    };
    let threads = if args.jobs == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { args.jobs };

    let pb = ProgressBar::new(jobs.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40.cyan/blue} {pos}/{len} runs  {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    pb.enable_steady_tick(Duration::from_millis(200));
    let wall = Instant::now();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Result<RunResult, String>>> = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..threads.min(jobs.len()) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(&job) = jobs.get(i) else { break };
                // One thread per run: the runs are tiny and spread over the cores instead.
                let r = gac::nn::par::with_threads(1, || match job.algo {
                    Algo::Gac => run_gac(job, ActorKind::Aiqn, args.gac_warmup, args.gac_iters, &sched),
                    Algo::GacIqn => run_gac(job, ActorKind::Iqn, args.gac_warmup, args.gac_iters, &sched),
                    Algo::Td3 => run_td3(job, args.td3_steps, &sched),
                });
                pb.set_message(format!("done: {} {} seed {}", job.which.env_id(), job.algo.label(), job.seed));
                pb.inc(1);
                results.lock().expect("no worker panicked").push(r);
            });
        }
    });
    pb.finish_and_clear();
    let train_time = wall.elapsed();
    let mut runs = results.into_inner().expect("no worker panicked").into_iter().collect::<Result<Vec<_>, _>>()?;
    let order = |r: &RunResult| {
        (bandits.iter().position(|&b| b == r.job.which), algos.iter().position(|&a| a == r.job.algo), r.job.seed)
    };
    runs.sort_by_key(order);

    println!(
        "{:<18} {:<8} {:>4} {:>6} {:>12} {:>12} {:>10} {:>10} {:>8}  verdict",
        "bandit", "algo", "seed", "iters", "mean action", "mean reward", "in global", "in local", "time"
    );
    for r in &runs {
        println!(
            "{:<18} {:<8} {:>4} {:>6} {:>12.4} {:>12.4} {:>10.3} {:>10.3} {:>7.1}s  {}",
            r.job.which.env_id(),
            r.job.algo.label(),
            r.job.seed,
            r.iterations,
            r.final_mean_action,
            r.final_mean_reward,
            r.global_fraction,
            r.local_fraction,
            r.elapsed.as_secs_f64(),
            verdict(r, args.threshold)
        );
    }
    let csv_path = args.out.join("runs.csv");
    write_csv(&csv_path, &runs, args.threshold).map_err(|e| format!("writing {}: {e}", csv_path.display()))?;
    println!();
    for &which in &bandits {
        let bandit = Bandit::new(which.config()).map_err(|e| e.to_string())?;
        let (g0, g1) = bandit.global_interval();
        for &algo in &algos {
            let group: Vec<&RunResult> = runs.iter().filter(|r| r.job.which == which && r.job.algo == algo).collect();
            let reached = group.iter().filter(|r| verdict(r, args.threshold) == "global").count();
            println!(
                "{}: {reached}/{} seeds reached the global mode on {} (>= {:.0}% of samples in [{g0}, {g1}])",
                algo.label(),
                group.len(),
                which.env_id(),
                100.0 * args.threshold
            );
        }
    }

    let plot_start = Instant::now();
    let mut written = Vec::new();
    for &which in &bandits {
        let bandit = Bandit::new(which.config()).map_err(|e| e.to_string())?;
        let group: Vec<&RunResult> = runs.iter().filter(|r| r.job.which == which).collect();
        for r in group.iter().filter(|r| r.job.seed == 0) {
            let path = args.out.join(format!("{}_{}_evolution.png", which.file_stem(), r.job.algo.file_stem()));
            evolution_figure(&path, &bandit, r).map_err(|e| format!("drawing {}: {e}", path.display()))?;
            written.push(path);
        }
        let path = args.out.join(format!("{}_learning_curve.png", which.file_stem()));
        learning_curve_figure(&path, &bandit, which, &group, &algos, args.threshold)
            .map_err(|e| format!("drawing {}: {e}", path.display()))?;
        written.push(path);
    }
    println!();
    println!(
        "{} runs trained in {:.1}s on {threads} thread(s); figures drawn in {:.1}s:",
        runs.len(),
        train_time.as_secs_f64(),
        plot_start.elapsed().as_secs_f64()
    );
    for p in [&csv_path].into_iter().chain(&written) {
        println!("  {}", p.display());
    }
    Ok(())
}

/// The table above as CSV, for the results report.
fn write_csv(path: &Path, runs: &[RunResult], threshold: f64) -> std::io::Result<()> {
    use std::io::Write;
    let mut text = String::from(
        "bandit,algo,seed,iterations,final_mean_action,final_mean_reward,global_fraction,local_fraction,verdict,seconds\n",
    );
    for r in runs {
        text.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{:.3}\n",
            r.job.which.env_id(),
            r.job.algo.label(),
            r.job.seed,
            r.iterations,
            r.final_mean_action,
            r.final_mean_reward,
            r.global_fraction,
            r.local_fraction,
            verdict(r, threshold),
            r.elapsed.as_secs_f64()
        ));
    }
    let tmp = path.with_extension("csv.tmp");
    std::fs::File::create(&tmp)?.write_all(text.as_bytes())?;
    std::fs::rename(tmp, path)
}
