//! TD3's and SAC's updates against PyTorch's, parameter by parameter (llm.c style).
//!
//! `benches/reference/make_baseline_fixtures.py` runs two updates of each algorithm the way
//! Stable-Baselines3's `train()` does, on tiny networks, and saves the starting networks, the
//! minibatches, the random draws each update consumed and every parameter after each update.
//! Here the same networks, minibatches and draws go through gac's `update_with`, and every
//! parameter, target, Adam moment and statistic must agree. Adam's first step moves a parameter
//! by lr sign(g) whatever the gradient's size, so the parameters check the gradients' signs and
//! the moments (exp_avg is 0.1 g after one step) their sizes. The fixture's learning rates (0.05)
//! and Polyak rate (0.3) make those moves far larger than the tolerance, so a wrong sign or
//! factor, a missing term, a step in the wrong order or a target fed by the wrong network fails
//! here.
//!
//! Run: `cargo test --release -p gac-core --test baselines_reference`.

use std::path::PathBuf;

use gac_core::agent::Agent;
use gac_core::config::{SacConfig, Td3Config};
use gac_core::replay::Batch;
use gac_core::sac::Sac;
use gac_core::td3::Td3;
use gac_nn::io::{TensorFile, TensorWriter};
use gac_nn::{Mlp, Module};

mod reference;
use reference::assert_moments;

fn fixture(name: &str) -> TensorFile {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name);
    TensorFile::open(&path).unwrap_or_else(|e| panic!("{e}: run benches/reference/make_baseline_fixtures.py"))
}

fn dims(f: &TensorFile) -> (usize, usize) {
    let meta = |key: &str| f.meta(key).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("fixture meta {key}"));
    (meta("obs_dim"), meta("act_dim"))
}

fn minibatch(f: &TensorFile, k: usize, n: usize) -> Batch {
    let get = |key: &str| f.get::<f32>(&format!("batch{k}.{key}"), None).expect("a fixture batch tensor");
    Batch {
        obs: get("obs"),
        action: get("action"),
        reward: get("reward"),
        next_obs: get("next_obs"),
        terminated: get("terminated"),
        size: n,
    }
}

fn scalar(f: &TensorFile, name: &str) -> f64 {
    f64::from(f.get::<f32>(name, Some(&[1])).expect("a fixture scalar")[0])
}

fn close(what: &str, got: f64, want: f64) {
    assert!((got - want).abs() <= 1e-5 + 1e-4 * want.abs(), "{what}: gac {got}, PyTorch {want}");
}

/// Every parameter of `net` against the fixture's `<prefix>.<parameter name>`.
fn assert_params(f: &TensorFile, prefix: &str, net: &Mlp<f32>) {
    net.visit_params(&mut |p| {
        let name = format!("{prefix}.{}", p.name);
        let want = f.get::<f32>(&name, Some(&p.shape)).expect("a fixture parameter");
        for (i, (&got, &w)) in p.value.iter().zip(&want).enumerate() {
            close(&format!("{name}[{i}]"), f64::from(got), f64::from(w));
        }
    });
}

#[test]
fn td3_updates_match_pytorch() {
    let f = fixture("td3_update.safetensors");
    let cfg: Td3Config = serde_json::from_str(f.meta("config").expect("fixture config")).expect("a Td3Config");
    let (od, ad) = dims(&f);
    let mut td3 = Td3::new(od, ad, &cfg, 0);
    {
        let (actor, actor_target, critics) = td3.networks_mut();
        f.load_module("init", actor).unwrap();
        f.load_module("init.target", actor_target).unwrap();
        for (net, target) in critics {
            f.load_module("init", net).unwrap();
            f.load_module("init.target", target).unwrap();
        }
    }
    for k in 1..=2 {
        let normals = f.get::<f64>(&format!("batch{k}.target_normals"), Some(&[cfg.batch_size, ad])).unwrap();
        let stats = td3.update_with(&minibatch(&f, k, cfg.batch_size), &normals);
        let after = format!("after{k}");
        // Update 1 steps the critics only (policy_delay 2); update 2 the actor and every target too.
        assert_params(&f, &after, td3.actor());
        assert_params(&f, &format!("{after}.target"), td3.actor_target());
        for i in 0..td3.num_critics() {
            assert_params(&f, &after, td3.critic(i));
            assert_params(&f, &format!("{after}.target"), td3.critic_target(i));
        }
        // Both critics' moments, and from update 2 the actor's (6 parameters a network, 2 moments each).
        assert_eq!(assert_moments(&f, k as u64, &td3, "", "opt.", 1e-7), if k == 1 { 24 } else { 36 });
        if k == 1 {
            let mut w = TensorWriter::new();
            td3.write_checkpoint("", &mut w);
            let checkpoint = TensorFile::from_bytes("gac's checkpoint".into(), w.to_bytes().unwrap()).unwrap();
            let untouched = checkpoint.get::<f32>("opt.actor.actor.0.weight.exp_avg", None).unwrap();
            assert!(untouched.iter().all(|&m| m == 0.0), "the actor's Adam moved before its delayed step");
        }
        close("critic_loss", stats.get("critic_loss").unwrap(), scalar(&f, &format!("{after}.critic_loss")));
        close("q_mean", stats.get("q_mean").unwrap(), scalar(&f, &format!("{after}.q_mean")));
        let got = stats.get("actor_loss").unwrap();
        if k == 1 {
            assert!(got.is_nan(), "update 1 has no actor step, yet its actor_loss is {got}");
        } else {
            close("actor_loss", got, scalar(&f, &format!("{after}.actor_loss")));
        }
    }
}

#[test]
fn sac_updates_match_pytorch() {
    let f = fixture("sac_update.safetensors");
    let cfg: SacConfig = serde_json::from_str(f.meta("config").expect("fixture config")).expect("a SacConfig");
    let (od, ad) = dims(&f);
    let mut sac = Sac::new(od, ad, &cfg, 0);
    {
        let (actor, critics) = sac.networks_mut();
        f.load_module("init", actor).unwrap();
        for (net, target) in critics {
            f.load_module("init", net).unwrap();
            f.load_module("init.target", target).unwrap();
        }
    }
    close("alpha at the start", sac.alpha(), cfg.initial_alpha);
    for k in 1..=2 {
        let noise = |at: &str| f.get::<f32>(&format!("batch{k}.normals_{at}"), Some(&[cfg.batch_size, ad])).unwrap();
        let stats = sac.update_with(&minibatch(&f, k, cfg.batch_size), &noise("s"), &noise("next"));
        let after = format!("after{k}");
        assert_params(&f, &after, sac.actor());
        let (_, critics) = sac.networks_mut();
        for (net, target) in critics {
            assert_params(&f, &after, net);
            assert_params(&f, &format!("{after}.target"), target);
        }
        for (stat, name) in [
            ("critic_loss", "critic_loss"),
            ("actor_loss", "actor_loss"),
            ("alpha_loss", "alpha_loss"),
            ("alpha", "alpha_used"),
            ("entropy", "entropy"),
            ("q_mean", "q_mean"),
        ] {
            close(stat, stats.get(stat).unwrap(), scalar(&f, &format!("{after}.{name}")));
        }
        close("alpha after the update", sac.alpha(), scalar(&f, &format!("{after}.alpha")));
        // The actor's and both critics' moments (6 parameters each, 2 moments) and the temperature's.
        assert_eq!(assert_moments(&f, k as u64, &sac, "", "opt.", 1e-7), 38);
    }
}
