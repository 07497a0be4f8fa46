//! The runner's `--precision`: it reaches the run's config and the kernel, and a resumed run keeps
//! the checkpoint's precision (it changes the numbers, unlike `--threads`). The run asks for bf16,
//! which is not the default (f32), so that each step tells the two apart; `runtime.toml` records
//! the precision each session really ran in (f32 where the CPU has no AMX). A binary of its own: precision is process-wide, and
//! the bridge tests compare runs bit for bit.

use gac::core::config::{Config, Precision};
use gac_py::runner::{self, Args, Outcome};

#[test]
fn precision_flag_is_stored_and_kept_on_resume() {
    let root = std::env::temp_dir().join(format!("gac-runner-precision-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let out = root.join("bf16");
    let args = Args {
        env: Some("Pendulum-v1".into()),
        steps: Some(300),
        warmup: Some(100),
        eval_every: Some(150),
        eval_episodes: Some(1),
        precision: Some(Precision::Bf16),
        out: Some(out.clone()),
        ..Args::default()
    };
    assert_ne!(Config::default().train.precision, Precision::Bf16, "the test needs a non-default precision");
    gac::nn::kernel::set_precision(Precision::F32);
    assert_eq!(runner::run(&args), Ok(Outcome::Finished { step: 300 }));
    let saved = Config::load(&out.join("config.toml")).unwrap();
    assert_eq!(saved.train.precision, Precision::Bf16);
    assert_eq!(gac::nn::kernel::precision(), Precision::Bf16);

    let resume = |p: Option<Precision>| Args {
        resume: true,
        steps: Some(400),
        precision: p,
        out: Some(out.clone()),
        ..Args::default()
    };
    let err = runner::run(&resume(Some(Precision::F32))).unwrap_err().to_string();
    assert!(err.contains("--precision f32") && err.contains("bf16"), "{err}");
    gac::nn::kernel::set_precision(Precision::F32);
    assert_eq!(runner::run(&resume(None)), Ok(Outcome::Finished { step: 400 }));
    assert_eq!(gac::nn::kernel::precision(), Precision::Bf16, "the resumed run set the checkpoint's precision");
    // runtime.toml: one session per start, each with what the products really ran in: bf16 only
    // where AMX is there.
    let sessions = |dir: &std::path::Path| -> Vec<toml::Table> {
        let text = std::fs::read_to_string(dir.join(runner::RUNTIME)).unwrap();
        let table: toml::Table = text.parse().unwrap();
        table["session"].as_array().unwrap().iter().map(|s| s.as_table().unwrap().clone()).collect()
    };
    let expected = if gac::nn::kernel::bf16_available() { "bf16" } else { "f32" };
    let ran = sessions(&out);
    assert_eq!(ran.len(), 2, "the first run and the resume");
    assert_eq!(ran.iter().map(|s| s["start_step"].as_integer().unwrap()).collect::<Vec<_>>(), [0, 300]);
    for s in &ran {
        assert_eq!(
            (s["precision_requested"].as_str(), s["precision_effective"].as_str()),
            (Some("bf16"), Some(expected))
        );
        assert!(s["threads"].as_integer().unwrap() >= 1 && s["amx"].as_str().is_some());
        assert_eq!(s["amx"].as_str() == Some("available"), gac::nn::kernel::bf16_available());
    }
    // The default, f32, is what a run without the flag asks for and runs in.
    gac::nn::kernel::set_precision(Precision::Bf16);
    let f32_out = root.join("f32");
    let args = Args { precision: None, out: Some(f32_out.clone()), ..args };
    assert_eq!(runner::run(&args), Ok(Outcome::Finished { step: 300 }));
    assert_eq!(Config::load(&f32_out.join("config.toml")).unwrap().train.precision, Precision::F32);
    assert_eq!(gac::nn::kernel::precision(), Precision::F32);
    let ran = sessions(&f32_out);
    assert_eq!(ran.len(), 1);
    assert_eq!(
        (ran[0]["precision_requested"].as_str(), ran[0]["precision_effective"].as_str()),
        (Some("f32"), Some("f32"))
    );
    let _ = std::fs::remove_dir_all(&root);
}
