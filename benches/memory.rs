//! Peak memory of a `paper` GAC agent at Hopper sizes with a full 200k replay buffer, after a
//! few iterations (so every scratch buffer has grown): prints a table from /proc/self/status.
//! `cargo bench --bench memory`.

use gac::core::agent::Agent;
use gac::core::config::Config;
use gac::core::gac::Gac;
use gac::core::replay::ReplayBuffer;

fn status_kib(key: &str) -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let cfg = Config::paper();
    let base = status_kib("VmRSS:");
    let mut replay = ReplayBuffer::new(cfg.train.replay_capacity, 11, 3).unwrap();
    for i in 0..cfg.train.replay_capacity {
        let x = (i % 97) as f32 / 97.0;
        replay.push(&[x; 11], &[x - 0.5; 3], x, &[x; 11], false);
    }
    let after_replay = status_kib("VmRSS:");
    let mut gac = cfg.gac.clone();
    gac.keep_top_fraction = Some(1.0);
    let mut agent = Gac::new(11, 3, &gac, 0, 2);
    for _ in 0..3 {
        agent.update(&replay);
    }
    let peak = status_kib("VmHWM:");
    let mib = |k: u64| k as f64 / 1024.0;
    println!("| what | MiB |");
    println!("|---|---|");
    println!("| process before (binary, runtime) | {:.1} |", mib(base));
    println!("| replay buffer, 200k transitions (obs 11, act 3) | {:.1} |", mib(after_replay - base));
    println!("| peak RSS after 3 paper iterations (all candidates kept) | {:.1} |", mib(peak));
    println!("| of which agent and scratch (peak - replay - base) | {:.1} |", mib(peak - after_replay));
}
