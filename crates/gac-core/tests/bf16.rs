//! The learning tests again with `precision = "bf16"`: the products' operands rounded to bf16
//! on AMX tiles (f32 accumulation; weights, gradients and Adam in f32). The same scenarios and
//! assertions as the f32 binaries (`learning/mod.rs`). Precision is process-wide, so the
//! scenarios run one after another in a single test, and each checks that the tile kernel really
//! ran where the CPU has AMX.

use std::time::Instant;

use gac_core::config::Precision;
use gac_nn::kernel;

mod learning;

/// Whether this machine's CPU advertises AMX with bf16 (then a silent fall-back to f32 must fail
/// the test rather than pass it in f32).
fn cpu_has_amx() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| s.contains(" amx_bf16") && s.contains(" amx_tile"))
}

fn check_ran_on_amx(what: &str, calls_before: usize) {
    if kernel::bf16_available() {
        assert!(kernel::bf16_calls() > calls_before, "{what}: no product ran on AMX");
    } else {
        eprintln!("{what}: AMX unavailable here, so this ran the f32 fall-back");
    }
}

#[test]
fn learning_scenarios_in_bf16() {
    if cpu_has_amx() && std::env::var_os("GAC_NO_AMX").is_none() {
        assert!(kernel::bf16_available(), "the CPU has AMX but the bf16 kernel is unavailable");
    }

    // First through the config: the trainer sets the precision from `train.precision`.
    kernel::set_precision(Precision::F32);
    let (calls, start) = (kernel::bf16_calls(), Instant::now());
    learning::gac_learns_pendulum(Precision::Bf16);
    assert_eq!(kernel::precision(), Precision::Bf16, "the trainer applies train.precision");
    check_ran_on_amx("Pendulum", calls);
    eprintln!("Pendulum in bf16: {:.1?}", start.elapsed());

    let scenarios: [(&str, fn()); 2] = [
        ("Proposition 1", learning::proposition_1_gac_finds_the_global_mode_in_5_of_5_seeds),
        ("correlated bandit", learning::correlated_bandit_aiqn_captures_the_correlation_iqn_cannot),
    ];
    for (what, scenario) in scenarios {
        let (calls, start) = (kernel::bf16_calls(), Instant::now());
        scenario();
        check_ran_on_amx(what, calls);
        eprintln!("{what} in bf16: {:.1?}", start.elapsed());
    }
}
