//! The checkpoint loader against damaged files: thousands of mutations of valid checkpoints of
//! each algorithm (bit flips, byte edits, truncations, appended junk, header edits, tensor shape,
//! dtype and offset edits, metadata edits), each loaded and restored. A load either fails with an
//! error or, for a file whose content did not change, restores a trainer that saves back to the
//! original bytes; it never panics. Mutations that keep the checksum valid by recomputing it
//! (a deliberate edit, `gac_nn::io::reseal`) reach the loader's own checks, which must refuse or
//! accept them without a panic too.

use std::ops::ControlFlow;
use std::panic::{catch_unwind, AssertUnwindSafe};

use gac_core::agent::Agent;
use gac_core::checkpoint::{self, Checkpoint};
use gac_core::config::{Algorithm, Config, GacConfig, SacConfig, Td3Config, TrainConfig};
use gac_core::envs;
use gac_core::gac::Gac;
use gac_core::sac::Sac;
use gac_core::td3::Td3;
use gac_core::trainer::Trainer;
use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

fn config(algorithm: Algorithm) -> Config {
    Config {
        algorithm,
        gac: GacConfig {
            actor_hidden: 8,
            cosine_features: 4,
            critic_hidden: vec![8, 8],
            samples: 4,
            uniform_samples: 4,
            batch_size: 16,
            sampler_block: 4,
            ..GacConfig::default()
        },
        td3: Td3Config { actor_hidden: vec![8, 8], critic_hidden: vec![8, 8], batch_size: 16, ..Td3Config::default() },
        sac: SacConfig { actor_hidden: vec![8, 8], critic_hidden: vec![8, 8], batch_size: 16, ..SacConfig::default() },
        train: TrainConfig {
            seed: 3,
            warmup_steps: 40,
            replay_capacity: 400, // the ring has wrapped by the save, and holds the episode in progress
            eval_every: 0,
            threads: 1,
            ..TrainConfig::default()
        },
    }
}

/// A checkpoint of `c`'s algorithm after 450 Pendulum steps (mid-episode, so loading replays the
/// episode so far), and a function that loads bytes into a fresh trainer and saves it back. The
/// loader builds the agent from the checkpoint's own config, as the runner and `load` do. `tag`
/// keeps the files of tests running at once apart.
fn checkpoint_and_loader<A: Agent>(
    c: &Config,
    tag: &str,
    new: impl Fn(&Config) -> A,
) -> (Vec<u8>, impl Fn(Vec<u8>) -> Outcome) {
    let pendulum = || envs::make("Pendulum-v1").unwrap();
    let mut t = Trainer::new(new(c), pendulum(), pendulum(), c.train.clone()).unwrap();
    t.run(450, &mut |_| ControlFlow::Continue(())).unwrap();
    assert!(!t.at_episode_boundary());
    let dir = std::env::temp_dir().join(format!("gac-fuzz-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("original.safetensors");
    checkpoint::save(&path, &t, c).unwrap();
    let original = std::fs::read(&path).unwrap();
    let c = c.clone();
    let load = move |bytes: Vec<u8>| {
        let ckpt = match Checkpoint::from_bytes("mutated.safetensors", bytes) {
            Ok(ckpt) => ckpt,
            Err(e) => return Outcome::Refused(e.to_string()),
        };
        match ckpt.restore(new(ckpt.config()), pendulum(), pendulum()) {
            Ok(restored) => {
                checkpoint::save(&path, &restored, &c).unwrap();
                Outcome::Restored(std::fs::read(&path).unwrap())
            }
            Err(e) => Outcome::Refused(e.to_string()),
        }
    };
    (original, load)
}

/// Two checkpoints hold the same content: the same tensors, bytes and metadata, whatever the
/// header's layout (a mutation may change its whitespace or key order without changing it).
fn same_content(a: &[u8], b: &[u8]) -> bool {
    split(a) == split(b)
}

enum Outcome {
    Refused(String),
    /// The restored trainer's checkpoint.
    Restored(Vec<u8>),
}

/// The header's JSON and the data after it.
fn split(bytes: &[u8]) -> (Value, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (serde_json::from_slice(&bytes[8..8 + n]).unwrap(), bytes[8 + n..].to_vec())
}

fn join(header: &Value, data: &[u8]) -> Vec<u8> {
    let mut text = serde_json::to_vec(header).unwrap();
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out.extend_from_slice(data);
    out
}

/// A random edit of the header's structure: a tensor's shape, dtype or offsets, or a metadata
/// value (the stored config's among them).
fn edit_header(original: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let (mut header, data) = split(original);
    let map = header.as_object_mut().unwrap();
    let names: Vec<String> = map.keys().filter(|k| *k != "__metadata__").cloned().collect();
    let name = &names[rng.random_range(0..names.len())];
    let huge = [0u64, 1, 2, 3, 7, 1 << 20, 1 << 40, u64::MAX / 4, u64::MAX];
    match rng.random_range(0..6) {
        0 => {
            let shape = map[name]["shape"].as_array_mut().unwrap();
            if shape.is_empty() {
                shape.push(Value::from(1));
            } else {
                let i = rng.random_range(0..shape.len());
                shape[i] = Value::from(huge[rng.random_range(0..huge.len())]);
            }
        }
        1 => {
            let shape = map[name]["shape"].as_array_mut().unwrap();
            match rng.random_range(0..3) {
                0 => shape.reverse(),
                1 => shape.push(Value::from(1)),
                _ => {
                    shape.pop();
                }
            }
        }
        2 => {
            let dtypes = ["F32", "F64", "BF16", "F16", "I64", "U8", "BOOL", "f32", "XYZ"];
            map[name]["dtype"] = Value::from(dtypes[rng.random_range(0..dtypes.len())]);
        }
        3 => {
            let offsets = map[name]["data_offsets"].as_array_mut().unwrap();
            let i = rng.random_range(0..2);
            let v = offsets[i].as_u64().unwrap();
            offsets[i] = Value::from(match rng.random_range(0..3) {
                0 => v.wrapping_add(4),
                1 => v.saturating_sub(4),
                _ => huge[rng.random_range(0..huge.len())],
            });
        }
        4 => {
            let meta = map["__metadata__"].as_object_mut().unwrap();
            let keys: Vec<String> = meta.keys().filter(|k| *k != gac_nn::io::CHECKSUM_KEY).cloned().collect();
            let key = &keys[rng.random_range(0..keys.len())];
            let values = ["", "0", "1", "-1", "1e400", "NaN", "18446744073709551616", "garbage", "[x]", "true"];
            let value = values[rng.random_range(0..values.len())];
            meta.insert(key.clone(), Value::from(value));
        }
        _ => {
            // The stored config, with a number changed or a line dropped.
            let meta = map["__metadata__"].as_object_mut().unwrap();
            let text = meta["config"].as_str().unwrap().to_string();
            let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
            let i = rng.random_range(0..lines.len());
            if rng.random_bool(0.5) {
                lines.remove(i);
            } else if let Some((k, _)) = lines[i].split_once(" = ") {
                let values = ["0", "1", "-3", "1e300", "100000000000000", "\"x\"", "[]", "nan"];
                lines[i] = format!("{k} = {}", values[rng.random_range(0..values.len())]);
            }
            meta.insert("config".into(), Value::from(lines.join("\n")));
        }
    }
    join(&header, &data)
}

/// A random raw mutation: the checksum is left as it was, so a load must fail unless the edit
/// did not change the content (whitespace in the header).
fn mutate_raw(original: &[u8], rng: &mut impl Rng) -> (Vec<u8>, &'static str) {
    let mut b = original.to_vec();
    let header_end = 8 + u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    match rng.random_range(0..7) {
        0 => {
            let i = rng.random_range(0..b.len());
            b[i] ^= 1 << rng.random_range(0..8);
            (b, "bit flip")
        }
        1 => {
            let i = rng.random_range(0..b.len());
            b[i] = rng.random();
            (b, "byte overwritten")
        }
        2 => {
            b.truncate(rng.random_range(0..b.len()));
            (b, "truncated")
        }
        3 => {
            let n = rng.random_range(1..64);
            b.extend((0..n).map(|_| rng.random::<u8>()));
            (b, "junk appended")
        }
        4 => {
            let i = rng.random_range(8..header_end);
            let chars = b"0123456789{}[],:\" .eE-aFxB\t\n";
            b[i] = chars[rng.random_range(0..chars.len())];
            (b, "header byte edited")
        }
        5 => {
            let i = rng.random_range(0..8);
            b[i] = rng.random();
            (b, "header length edited")
        }
        _ => (edit_header(original, rng), "header structure edited, checksum kept"),
    }
}

fn fuzz<A: Agent>(algorithm: Algorithm, new: impl Fn(&Config) -> A) {
    gac_nn::par::set_threads(1);
    let c = config(algorithm);
    let (original, load) = checkpoint_and_loader(&c, &format!("{algorithm:?}"), new);
    match load(original.clone()) {
        Outcome::Restored(saved) => {
            assert!(same_content(&saved, &original), "{algorithm:?}: an unchanged checkpoint saves back as it was")
        }
        Outcome::Refused(e) => panic!("{algorithm:?}: the unchanged checkpoint was refused: {e}"),
    }
    let mut rng = ChaCha8Rng::seed_from_u64(algorithm as u8 as u64);
    let (mut refused, mut restored, mut resealed_restored) = (0, 0, 0);
    for i in 0..4000 {
        // Every third mutation is resealed: a deliberate edit that only the loader's own checks
        // can refuse.
        let reseal = i % 3 == 2;
        let (bytes, kind) = if reseal {
            let edited =
                if rng.random_bool(0.5) { edit_header(&original, &mut rng) } else { mutate_raw(&original, &mut rng).0 };
            match gac_nn::io::reseal(&edited) {
                Ok(b) => (b, "edited and resealed"),
                Err(_) => (edited, "edited, not resealable"),
            }
        } else {
            mutate_raw(&original, &mut rng)
        };
        let outcome = catch_unwind(AssertUnwindSafe(|| load(bytes.clone())))
            .unwrap_or_else(|_| panic!("{algorithm:?}: mutation {i} ({kind}) made the loader panic"));
        match outcome {
            Outcome::Refused(e) => {
                assert!(e.contains("mutated.safetensors"), "{algorithm:?}: mutation {i} ({kind}): names the file: {e}");
                refused += 1;
            }
            Outcome::Restored(saved) if reseal => {
                resealed_restored += 1;
                drop(saved);
            }
            Outcome::Restored(saved) => {
                assert!(
                    same_content(&saved, &original),
                    "{algorithm:?}: mutation {i} ({kind}) loaded, so it must restore exactly the original state"
                );
                restored += 1;
            }
        }
    }
    eprintln!(
        "{algorithm:?}: {refused} refused, {restored} restored unchanged, {resealed_restored} resealed edits restored"
    );
    assert!(refused > 3000, "nearly every mutation is refused: {refused}");
}

#[test]
fn damaged_td3_checkpoints_are_refused_without_panics() {
    fuzz(Algorithm::Td3, |c| Td3::new(3, 1, &c.td3, c.train.seed));
}

#[test]
fn damaged_sac_checkpoints_are_refused_without_panics() {
    fuzz(Algorithm::Sac, |c| Sac::new(3, 1, &c.sac, c.train.seed));
}

#[test]
fn damaged_gac_checkpoints_are_refused_without_panics() {
    fuzz(Algorithm::Gac, |c| Gac::new(3, 1, &c.gac, c.train.seed, c.train.threads));
}

#[test]
fn a_flipped_bit_is_reported_as_a_checksum_mismatch_and_old_files_load_unchecked() {
    gac_nn::par::set_threads(1);
    let c = config(Algorithm::Td3);
    let (original, load) = checkpoint_and_loader(&c, "flipped", |c| Td3::new(3, 1, &c.td3, c.train.seed));
    // A bit in the middle of the data: the replay buffer's or a weight's value changes.
    let mut flipped = original.clone();
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0x10;
    match load(flipped) {
        Outcome::Refused(e) => assert!(e.contains("checksum mismatch") && e.contains("mutated.safetensors"), "{e}"),
        Outcome::Restored(_) => panic!("a flipped bit in the data loaded"),
    }
    // Its checksum removed: refused, since the format says it has one.
    let (mut header, data) = split(&original);
    header["__metadata__"].as_object_mut().unwrap().remove(gac_nn::io::CHECKSUM_KEY);
    match load(join(&header, &data)) {
        Outcome::Refused(e) => assert!(e.contains("without its checksum"), "{e}"),
        Outcome::Restored(_) => panic!("a v2 checkpoint without its checksum loaded"),
    }
    // The file as gac wrote it before checksums (format v1): loads, and says it was not checked.
    header["__metadata__"]["format"] = Value::from(checkpoint::FORMAT_V1);
    let old = join(&header, &data);
    let ckpt = Checkpoint::from_bytes("old.safetensors", old.clone()).unwrap();
    assert!(!ckpt.has_checksum());
    assert!(Checkpoint::from_bytes("new.safetensors", original.clone()).unwrap().has_checksum());
    match load(old) {
        Outcome::Restored(saved) => {
            assert!(same_content(&saved, &original), "an old file restores the same state, saved with a checksum")
        }
        Outcome::Refused(e) => panic!("a checkpoint without a checksum was refused: {e}"),
    }
}
