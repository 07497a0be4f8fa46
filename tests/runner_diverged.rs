//! A run whose agent diverges (its action comes out non-finite, or a tensor of it at an
//! evaluation) ends with `RunError::Diverged` and a `DIVERGED` record under `--out` that names the
//! step, so that a grid script can tell the agent's failure from the program's. A resume of it is
//! refused; a fresh start in the folder removes the stale record. Without evaluations the check
//! comes at the final checkpoint.

use gac_py::runner::{self, Args, Outcome, RunError, DIVERGED};
use serde_json::json;

#[test]
fn a_diverging_agent_writes_its_record_and_a_sound_run_removes_it() {
    let root = std::env::temp_dir().join(format!("gac-runner-diverged-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    // TD3's actor puts out NaN once its critic has; GAC's keeps no candidate and stays finite,
    // so its divergence shows in its tensors at the next evaluation.
    for algo in [runner::AlgoArg::Td3, runner::AlgoArg::Gac] {
        diverge_then_train(&root.join(format!("{algo:?}")), algo);
    }
    // No evaluation at all: GAC's NaN critic is found before the final checkpoint is written.
    let out = root.join("gac-no-evaluations");
    let args = Args { eval_every: Some(0), ..diverging(&out, runner::AlgoArg::Gac, 1e30) };
    let err = runner::run(&args).unwrap_err();
    assert!(matches!(err, RunError::Diverged { step: 600, .. }), "{err:?}");
    assert!(err.to_string().contains("holds a NaN or an infinity after 600 training steps"), "{err}");
    assert!(out.join(DIVERGED).exists() && !out.join(runner::CHECKPOINT).exists(), "a diverged agent was saved");
    let _ = std::fs::remove_dir_all(&root);
}

/// A run of `algo` on Pendulum for 600 steps (learning from 200, evaluations every 200) with the
/// critic's learning rate `critic_lr`.
fn diverging(out: &std::path::Path, algo: runner::AlgoArg, critic_lr: f64) -> Args {
    Args {
        env: Some("Pendulum-v1".into()),
        algo: Some(algo),
        steps: Some(600),
        warmup: Some(200),
        eval_every: Some(200),
        eval_episodes: Some(1),
        out: Some(out.to_path_buf()),
        no_tensorboard: true,
        // Adam's first steps move each weight by about the learning rate: 1e30 overflows the
        // critic's products, and its NaN gradient reaches the actor.
        overrides: vec![("critic_lr".into(), json!(critic_lr))],
        ..Args::default()
    }
}

fn diverge_then_train(out: &std::path::Path, algo: runner::AlgoArg) {
    let args = |critic_lr: f64| diverging(out, algo, critic_lr);
    let err = runner::run(&args(1e30)).unwrap_err();
    let RunError::Diverged { step, message } = &err else { panic!("{algo:?}: expected Diverged, got {err:?}") };
    assert!((200..=600).contains(step), "{algo:?} diverged at {step}, after learning started at 200");
    assert!(message.contains("the agent diverged") && message.contains("NaN"), "{algo:?}: {message}");
    assert_eq!(err.exit_status(), runner::DIVERGED_STATUS);
    let record: toml::Table = std::fs::read_to_string(out.join(DIVERGED)).unwrap().parse().unwrap();
    assert_eq!(record["step"].as_integer(), Some(*step as i64));
    assert_eq!(record["message"].as_str(), Some(message.as_str()));
    // Resuming it is refused while the record is there, and leaves the record.
    let resume = Args { resume: true, out: Some(out.to_path_buf()), ..Args::default() };
    let refused = runner::run(&resume).unwrap_err();
    assert!(matches!(refused, RunError::Usage(_)), "{refused:?}");
    assert!(refused.to_string().contains(&format!("diverged at step {step}")), "{refused}");
    assert!(out.join(DIVERGED).exists());

    // The same folder, started afresh with a learning rate that trains: the record goes.
    std::fs::remove_file(out.join(runner::CHECKPOINT)).unwrap();
    assert_eq!(runner::run(&args(3e-4)), Ok(Outcome::Finished { step: 600 }));
    assert_eq!(RunError::Failed("any other failure".into()).exit_status(), 1);
    assert!(!out.join(DIVERGED).exists(), "a stale DIVERGED record was left");
}
