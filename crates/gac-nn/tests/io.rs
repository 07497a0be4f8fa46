//! safetensors round trips and clear errors for bad files.

use std::path::PathBuf;

use gac_nn::io::{load_module, save_module, TensorFile, TensorWriter};
use gac_nn::param::Module;
use gac_nn::{Activation, Adam, AdamConfig, Gru, Mlp, Mode, NnError};
use rand::SeedableRng;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gac-nn-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn mlp(seed: u64) -> Mlp<f32> {
    Mlp::new(
        "q1",
        &[4, 8, 1],
        Activation::LEAKY,
        Activation::Identity,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(seed),
    )
}

#[test]
fn module_round_trip_and_pytorch_names() {
    let path = tmp("mlp.safetensors");
    let a = mlp(1);
    save_module(&path, &a).unwrap();
    let mut b = mlp(2);
    assert_ne!(a.flat_values(), b.flat_values());
    load_module(&path, &mut b).unwrap();
    assert_eq!(a.flat_values(), b.flat_values());
    let f = TensorFile::open(&path).unwrap();
    let mut names: Vec<&str> = f.names().collect();
    names.sort();
    assert_eq!(names, ["q1.0.bias", "q1.0.weight", "q1.2.bias", "q1.2.weight"]);
    assert_eq!(f.shape("q1.0.weight"), Some(&[8usize, 4][..]));
    let mut gru = Gru::<f32>::new("gru", 6, 5, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0));
    save_module(&tmp("gru.safetensors"), &gru).unwrap();
    let f = TensorFile::open(&tmp("gru.safetensors")).unwrap();
    assert_eq!(f.shape("gru.weight_ih_l0"), Some(&[15usize, 6][..]));
    assert_eq!(f.shape("gru.weight_hh_l0"), Some(&[15usize, 5][..]));
    f.load_module("", &mut gru).unwrap();
}

#[test]
fn truncated_and_corrupt_files_are_errors_not_panics() {
    let path = tmp("full.safetensors");
    save_module(&path, &mlp(1)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    for cut in [0, 4, 8, 20, bytes.len() / 2, bytes.len() - 1] {
        let p = tmp("cut.safetensors");
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let err = load_module(&p, &mut mlp(2)).unwrap_err();
        assert!(matches!(err, NnError::Format { .. }), "cut at {cut}: {err}");
        assert!(err.to_string().contains("truncated or corrupt"), "{err}");
    }
    let mut garbage = bytes.clone();
    garbage[8..16].copy_from_slice(b"not json");
    let p = tmp("garbage.safetensors");
    std::fs::write(&p, &garbage).unwrap();
    assert!(matches!(load_module(&p, &mut mlp(2)).unwrap_err(), NnError::Format { .. }));
    let missing = load_module(&tmp("does-not-exist.safetensors"), &mut mlp(2)).unwrap_err();
    assert!(matches!(missing, NnError::Io { .. }), "{missing}");
}

#[test]
fn shape_mismatch_and_missing_or_extra_tensors_name_the_tensor() {
    let path = tmp("shapes.safetensors");
    save_module(&path, &mlp(1)).unwrap();
    let mut wider = Mlp::<f32>::new(
        "q1",
        &[4, 9, 1],
        Activation::LEAKY,
        Activation::Identity,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let before = wider.flat_values();
    let err = load_module(&path, &mut wider).unwrap_err();
    assert!(matches!(&err, NnError::ShapeMismatch { name, .. } if name == "q1.0.weight"), "{err}");
    assert!(err.to_string().contains("q1.0.weight"));
    assert_eq!(wider.flat_values(), before, "a failed load leaves the module unchanged");
    let mut deeper = Mlp::<f32>::new(
        "q1",
        &[4, 8, 8, 1],
        Activation::LEAKY,
        Activation::Identity,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let err = load_module(&path, &mut deeper).unwrap_err();
    assert!(matches!(&err, NnError::ShapeMismatch { name, .. } if name == "q1.2.weight"), "{err}");
    let mut renamed = Mlp::<f32>::new(
        "q2",
        &[4, 8, 1],
        Activation::LEAKY,
        Activation::Identity,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let err = TensorFile::open(&path).unwrap().load_module("", &mut renamed).unwrap_err();
    assert!(matches!(&err, NnError::MissingTensor { name, .. } if name == "q2.0.weight"), "{err}");
    let mut shallower = Mlp::<f32>::new(
        "q1",
        &[4, 1],
        Activation::LEAKY,
        Activation::Identity,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(0),
    );
    let err = load_module(&path, &mut shallower).unwrap_err();
    assert!(matches!(&err, NnError::UnexpectedTensor { .. } | NnError::ShapeMismatch { .. }), "{err}");
}

#[test]
fn nan_weights_are_refused() {
    let mut m = mlp(1);
    m.layers[0].weight.value[3] = f32::NAN;
    let path = tmp("nan.safetensors");
    save_module(&path, &m).unwrap();
    let err = load_module(&path, &mut mlp(2)).unwrap_err();
    assert!(matches!(&err, NnError::NonFinite { name, index: 3, .. } if name == "q1.0.weight"), "{err}");
    // For looking at a diverged network, get_raw hands the NaN over; get refuses it.
    let f = TensorFile::open(&path).unwrap();
    assert!(matches!(f.get::<f32>("q1.0.weight", None), Err(NnError::NonFinite { index: 3, .. })));
    let raw = f.get_raw::<f32>("q1.0.weight", None).unwrap();
    assert!(raw[3].is_nan() && raw.len() == m.layers[0].weight.value.len());
    assert_eq!(raw[2].to_bits(), m.layers[0].weight.value[2].to_bits());
}

#[test]
fn adam_state_round_trip_continues_identically() {
    let x = vec![0.5f32, -1.0, 0.25, 2.0, 1.0, 0.0, -0.5, 0.3];
    let train = |m: &mut Mlp<f32>, adam: &mut Adam<f32>| {
        m.zero_grad();
        m.forward(&x, 2, Mode::Train);
        m.backward(&[1.0, -1.0], None);
        adam.step(m);
    };
    let mut a = mlp(3);
    let mut opt_a = Adam::for_module(AdamConfig::with_lr(1e-2), &a);
    for _ in 0..3 {
        train(&mut a, &mut opt_a);
    }
    let path = tmp("adam.safetensors");
    let mut w = TensorWriter::new();
    w.add_module("net", &a).add_adam("opt", &opt_a, &a);
    w.write(&path).unwrap();
    let f = TensorFile::open(&path).unwrap();
    let mut b = mlp(4);
    let mut opt_b = Adam::<f32>::new(AdamConfig::with_lr(1e-2));
    f.load_module("net", &mut b).unwrap();
    f.load_adam("opt", &mut opt_b, &b).unwrap();
    assert_eq!(opt_b.step, 3);
    train(&mut a, &mut opt_a);
    train(&mut b, &mut opt_b);
    assert_eq!(a.flat_values(), b.flat_values());
}

#[test]
fn atomic_write_leaves_no_temporary_files() {
    let dir = std::env::temp_dir().join(format!("gac-nn-atomic-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = dir.join("m.safetensors");
    save_module(&path, &mlp(1)).unwrap();
    save_module(&path, &mlp(2)).unwrap();
    let entries: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(entries.len(), 1, "{entries:?}");
    let mut m = mlp(3);
    load_module(&path, &mut m).unwrap();
    assert_eq!(m.flat_values(), mlp(2).flat_values());
}
