//! GAC's three evaluation policies on one training run, at equal steps: every `EVAL_EVERY` steps
//! the same agent is evaluated with `median`, `sample` and `best_of_n`, each over the same
//! episodes (the trainer's evaluation seeds). Evaluating touches no training stream, so the run
//! trains exactly as one with a single evaluation policy would.
//!
//! ```text
//! cargo run --release -p gac-py --features embed --example eval_policies -- \
//!     [--env Hopper-v5] [--preset fast] [--config FILE] [--seed 0] [--steps 100000] \
//!     [--eval-every 5000] [--episodes 10] [--out results/eval_policies/Hopper-v5-s0.csv]
//! ```
//!
//! Writes one CSV row per (step, policy): `step,policy,mean_return,returns`.

use std::io::Write;
use std::path::PathBuf;

use gac_core::config::{Config, EvalPolicy};
use gac_core::gac::Gac;
use gac_core::trainer::Trainer;

fn main() {
    let mut args = std::env::args().skip(1);
    let (mut env_id, mut preset, mut config_path) = ("Hopper-v5".to_string(), "fast".to_string(), None);
    let (mut seed, mut steps, mut every, mut episodes) = (0u64, 100_000u64, 5_000u64, 10usize);
    let mut out = None;
    while let Some(flag) = args.next() {
        let value = args.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--env" => env_id = value,
            "--preset" => preset = value,
            "--config" => config_path = Some(PathBuf::from(value)),
            "--seed" => seed = value.parse().expect("--seed"),
            "--steps" => steps = value.parse().expect("--steps"),
            "--eval-every" => every = value.parse().expect("--eval-every"),
            "--episodes" => episodes = value.parse().expect("--episodes"),
            "--out" => out = Some(PathBuf::from(value)),
            other => panic!("unknown flag {other}"),
        }
    }
    let mut config = match config_path {
        Some(p) => Config::load(&p).unwrap_or_else(|e| panic!("{e}")),
        None => Config::preset_for(&preset, Some(&env_id)).unwrap_or_else(|e| panic!("{e}")),
    };
    config.train.seed = seed;
    config.train.eval_every = 0;
    config.train.threads = 1;
    let out = out.unwrap_or_else(|| PathBuf::from(format!("results/eval_policies/{env_id}-s{seed}.csv")));
    std::fs::create_dir_all(out.parent().expect("a file path")).expect("creating the output folder");

    gac_py::embed::reexec_if_wrong_libpython().unwrap_or_else(|e| panic!("{e}"));
    gac_py::setup().unwrap_or_else(|e| panic!("{e}"));
    gac_nn::par::set_threads(1);
    let env = gac_py::make_env(&env_id).unwrap_or_else(|e| panic!("{e}"));
    let eval_env = gac_py::make_env(&env_id).unwrap_or_else(|e| panic!("{e}"));
    let (od, ad) = (env.observation_space().dim(), env.action_space().dim());
    let agent = Gac::new(od, ad, &config.gac, seed, 1);
    let mut trainer = Trainer::new(agent, env, eval_env, config.train.clone()).unwrap_or_else(|e| panic!("{e}"));

    let mut csv = std::fs::File::create(&out).expect("creating the CSV");
    writeln!(csv, "step,policy,mean_return,returns").unwrap();
    let policies = [("median", EvalPolicy::Median), ("sample", EvalPolicy::Sample), ("best_of_n", EvalPolicy::BestOfN)];
    let started = std::time::Instant::now();
    while trainer.step() < steps {
        let until = (trainer.step() / every + 1) * every;
        trainer.run(until.min(steps), &mut |_| std::ops::ControlFlow::Continue(())).unwrap_or_else(|e| panic!("{e}"));
        let mut line = format!("step {:>7} ({:.0} s):", trainer.step(), started.elapsed().as_secs_f64());
        for (name, policy) in policies {
            trainer.agent.cfg.eval_policy = policy;
            let r = trainer.evaluate(episodes).unwrap_or_else(|e| panic!("{e}"));
            let returns: Vec<String> = r.returns.iter().map(|x| format!("{x:.1}")).collect();
            writeln!(csv, "{},{name},{:.2},{}", trainer.step(), r.mean_return, returns.join(" ")).unwrap();
            line += &format!(" {name} {:.0}", r.mean_return);
        }
        csv.flush().unwrap();
        eprintln!("{line}");
    }
}
