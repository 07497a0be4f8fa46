//! What the PyTorch-reference tests share: Adam's moments in gac's checkpoint against a fixture's.

use gac_core::agent::Agent;
use gac_nn::io::{TensorFile, TensorWriter};

/// Adam's moments in gac's checkpoint of `agent`, written under `checkpoint_prefix`, against
/// every `after<k>.opt.<name>` of the fixture (PyTorch's, `<name>` being the checkpoint's name
/// after `under`: TD3 and SAC keep their optimisers under `opt.`, GAC beside its networks),
/// within `abs_tol + 1e-3 |x|`; returns how many tensors were compared.
pub fn assert_moments(
    f: &TensorFile,
    k: u64,
    agent: &dyn Agent,
    checkpoint_prefix: &str,
    under: &str,
    abs_tol: f64,
) -> usize {
    let mut w = TensorWriter::new();
    agent.write_checkpoint(checkpoint_prefix, &mut w);
    let checkpoint = TensorFile::from_bytes("gac's checkpoint".into(), w.to_bytes().unwrap()).unwrap();
    let prefix = format!("after{k}.opt.");
    let mut compared = 0;
    for name in f.names().filter(|n| n.starts_with(&prefix)) {
        let key = format!("{under}{}", &name[prefix.len()..]);
        let want = f.get::<f32>(name, None).unwrap();
        let got = checkpoint.get::<f32>(&key, f.shape(name)).unwrap_or_else(|e| panic!("{key}: {e}"));
        for (i, (&g, &w)) in got.iter().zip(&want).enumerate() {
            let (g, w) = (f64::from(g), f64::from(w));
            assert!((g - w).abs() <= abs_tol + 1e-3 * w.abs(), "{key}[{i}] after update {k}: gac {g}, PyTorch {w}");
        }
        compared += 1;
    }
    compared
}
