//! TensorBoard event files, written directly: scalars only, which is all a training run logs.
//!
//! The format is small enough to write without TensorFlow or a protobuf crate: a file of
//! records, each `length (u64 LE), masked CRC-32C of the length, payload, masked CRC-32C of the
//! payload`, where a payload is a serialised `tensorflow.Event` protobuf. The messages used:
//!
//! ```text
//! Event      { double wall_time = 1; int64 step = 2; string file_version = 3;
//!              Summary summary = 5; SessionLog session_log = 6; }
//! Summary    { repeated Value value = 1; }   Value { string tag = 1; float simple_value = 2; }
//! SessionLog { SessionStatus status = 1; }   // START = 1
//! ```
//!
//! A resumed run writes a new file that opens with `SessionLog START` at the step it resumed
//! from; TensorBoard then drops the earlier files' points past that step (the work redone since
//! the checkpoint), as it does for TensorFlow's own restarts.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), the checksum TFRecord uses, bytewise from a table.
fn crc32c(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 { 0x82f6_3b78 ^ (c >> 1) } else { c >> 1 };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut c = !0u32;
    for &b in bytes {
        c = TABLE[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field: its key, the length, the bytes.
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, u64::from(field << 3 | 2));
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn event(wall_time: f64, step: u64, body: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
    let mut e = Vec::with_capacity(64);
    e.push(1 << 3 | 1); // wall_time: fixed64
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(2 << 3); // step: varint
    varint(&mut e, step);
    body(&mut e);
    e
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// One event file under a run's folder.
pub struct EventWriter {
    path: PathBuf,
    file: BufWriter<File>,
}

impl EventWriter {
    /// A new event file in `dir` (created if needed), named as TensorFlow names them so that
    /// TensorBoard finds it. `resumed_at`: the step a resumed run continues from.
    pub fn create(dir: &Path, resumed_at: Option<u64>) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
        let host = if host.is_empty() { "localhost".to_string() } else { host };
        let stamp = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        // The pid keeps two writers started in the same second apart.
        let path = dir.join(format!("events.out.tfevents.{stamp}.{host}.{}.gac", std::process::id()));
        let mut w = Self { file: BufWriter::new(File::create(&path)?), path };
        w.record(&event(now(), 0, |e| bytes_field(e, 3, b"brain.Event:2")))?;
        if let Some(step) = resumed_at {
            w.record(&event(now(), step, |e| bytes_field(e, 6, &[1 << 3, 1])))?;
        }
        w.file.flush()?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, payload: &[u8]) -> std::io::Result<()> {
        let len = (payload.len() as u64).to_le_bytes();
        self.file.write_all(&len)?;
        self.file.write_all(&masked_crc(&len).to_le_bytes())?;
        self.file.write_all(payload)?;
        self.file.write_all(&masked_crc(payload).to_le_bytes())
    }

    /// Scalars `(tag, value)` at `step`, in one event; non-finite values are skipped (TensorBoard
    /// would draw them as gaps anyway, and a NaN loss is in progress.csv).
    pub fn scalars(&mut self, step: u64, values: &[(&str, f64)]) -> std::io::Result<()> {
        let mut summary = Vec::new();
        for (tag, v) in values.iter().filter(|(_, v)| v.is_finite()) {
            let mut value = Vec::new();
            bytes_field(&mut value, 1, tag.as_bytes());
            value.push(2 << 3 | 5); // simple_value: fixed32
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            bytes_field(&mut summary, 1, &value);
        }
        if summary.is_empty() {
            return Ok(());
        }
        self.record(&event(now(), step, |e| bytes_field(e, 5, &summary)))
    }

    /// Makes what was written visible to TensorBoard (the runner calls it at every evaluation).
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// The name TensorBoard shows for an update statistic, CleanRL's way: losses under `losses/`,
/// everything else under `charts/`.
pub fn stat_tag(name: &str) -> String {
    if name.ends_with("_loss") {
        format!("losses/{name}")
    } else {
        format!("charts/{name}")
    }
}

/// The scalars of one finished training episode, under the names the runner and `learn` both
/// write: its return, length and steps per second, and each update statistic's mean over the
/// episode (`(name, mean)`, tagged by [`stat_tag`]).
pub fn episode_scalars<'a>(
    ret: f64,
    length: u64,
    steps_per_s: f64,
    stat_means: impl IntoIterator<Item = (&'a str, f64)>,
) -> Vec<(String, f64)> {
    let mut values = vec![
        ("charts/episodic_return".to_string(), ret),
        ("charts/episodic_length".to_string(), length as f64),
        ("charts/SPS".to_string(), steps_per_s),
    ];
    values.extend(stat_means.into_iter().map(|(name, mean)| (stat_tag(name), mean)));
    values
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The check value of CRC-32C (RFC 3720, B.4) and of an empty input.
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(b""), 0);
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
    }

    #[test]
    fn records_frame_their_payloads_with_checksums() {
        let dir = std::env::temp_dir().join(format!("gac-tb-test-{}", std::process::id()));
        let mut w = EventWriter::create(&dir, Some(40)).unwrap();
        w.scalars(50, &[("charts/x", 1.5), ("losses/nan", f64::NAN)]).unwrap();
        w.scalars(60, &[("losses/nan", f64::NAN)]).unwrap(); // nothing finite: no event
        w.flush().unwrap();
        let bytes = std::fs::read(w.path()).unwrap();
        let mut records = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            assert_eq!(u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap()), masked_crc(&bytes[at..at + 8]));
            let payload = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(payload));
            records.push(payload.to_vec());
            at += 16 + len;
        }
        assert_eq!(at, bytes.len());
        assert_eq!(records.len(), 3, "file version, session start, one summary");
        let has = |r: &[u8], part: &[u8]| r.windows(part.len()).any(|w| w == part);
        assert!(has(&records[0], b"brain.Event:2"));
        assert!(has(&records[1], &[0x32, 2, 0x08, 1]), "SessionLog START");
        assert!(has(&records[2], b"charts/x") && !has(&records[2], b"losses/nan"));
        assert!(has(&records[2], &1.5f32.to_le_bytes()));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn statistics_are_named_as_cleanrl_names_them() {
        assert_eq!(stat_tag("critic_loss"), "losses/critic_loss");
        assert_eq!(stat_tag("kept_fraction"), "charts/kept_fraction");
    }
}
