//! GAC learns Pendulum-v1 (gymnasium's dynamics, reward and 200-step limit).

mod learning;

#[test]
fn gac_learns_pendulum() {
    learning::gac_learns_pendulum(gac_core::config::Precision::F32);
}
