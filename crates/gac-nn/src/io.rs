//! safetensors files with PyTorch `state_dict` names and shapes, written atomically.
//!
//! A file written by [`save_module`] loads into the equivalent PyTorch module with
//! `module.load_state_dict(safetensors.torch.load_file(path))`. Reading never panics on bad
//! input: a truncated or corrupt file, a missing tensor, a shape, dtype or NaN problem is an
//! [`NnError`] that names the file and the tensor.
//!
//! Every file written here carries a checksum in its metadata ([`CHECKSUM_KEY`]), checked when it
//! is read, so that a flipped bit or a hand edit is refused instead of loading different numbers.
//! Files without one (written by other tools, or by gac before it had checksums) still load;
//! [`TensorFile::has_checksum`] tells a caller that wants to say so.

use std::collections::{BTreeMap, HashMap};
use std::fs;
use std::io::Write;
use std::ops::Range;
use std::path::Path;

use safetensors::tensor::{Metadata, TensorView};
use safetensors::{Dtype, SafeTensors};

use crate::adam::Adam;
use crate::error::NnError;
use crate::param::{prefixed, Module};
use crate::scalar::Scalar;

/// Writes `bytes` to `path` so that a crash leaves either the old file or the new one: write a
/// temporary file beside it, fsync it, read it back and compare (which catches a short or failed
/// write, not a disk that loses data after it acknowledged it), rename it over the target, then
/// fsync the directory. The old file is only replaced by a new one that read back whole.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    static WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(dir)?;
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    // Unique per call, so that two threads writing the same path never share a temporary file.
    let n = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = dir.join(format!(".{file_name}.tmp-{}-{n}", std::process::id()));
    let result = (|| {
        let mut file = fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        if fs::read(&tmp)? != bytes {
            return Err(std::io::Error::other(format!(
                "{} did not read back as written; {} was left as it was",
                tmp.display(),
                path.display()
            )));
        }
        fs::rename(&tmp, path)?;
        if let Ok(d) = fs::File::open(dir) {
            // Not every filesystem supports syncing a directory; the rename is done either way.
            let _ = d.sync_all();
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// The metadata entry holding a file's checksum: `crc32:` and 8 hex digits, the CRC-32 of the
/// header's content (each tensor's name, dtype, shape and offsets, and every other metadata
/// entry, in name order) followed by the data. Whitespace in the header does not count.
pub const CHECKSUM_KEY: &str = "gac.checksum";

fn checksum(metadata: &Metadata, data: &[u8]) -> String {
    let mut h = crc32fast::Hasher::new();
    let mut tensors: Vec<_> = metadata.tensors().into_iter().collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, info) in tensors {
        let (start, end) = info.data_offsets;
        h.update(format!("{name}\0{:?}\0{:?}\0{start}\0{end}\n", info.dtype, info.shape).as_bytes());
    }
    if let Some(meta) = metadata.metadata() {
        let mut entries: Vec<_> = meta.iter().filter(|(k, _)| k.as_str() != CHECKSUM_KEY).collect();
        entries.sort();
        for (k, v) in entries {
            h.update(format!("{}\0{k}\0{v}\n", k.len()).as_bytes());
        }
    }
    h.update(data);
    format!("crc32:{:08x}", h.finalize())
}

/// A safetensors file's bytes with its checksum recomputed: how [`TensorWriter::to_bytes`] signs
/// what it serialised, and the way to accept a file edited on purpose (by hand or by a tool that
/// keeps the metadata but not the checksum). The header is written again with sorted keys; the
/// tensors and the data are left as they are. Bytes that are not a readable safetensors file are an error.
pub fn reseal(bytes: &[u8]) -> Result<Vec<u8>, NnError> {
    let invalid = |e: String| NnError::Invalid(format!("resealing: {e}"));
    let (header_len, parsed) = SafeTensors::read_metadata(bytes).map_err(|e| invalid(e.to_string()))?;
    let data = &bytes[8 + header_len..];
    let mut header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + header_len]).map_err(|e| invalid(e.to_string()))?;
    let object = header.as_object_mut().ok_or_else(|| invalid("the header is not a JSON object".into()))?;
    let meta = object.entry("__metadata__").or_insert_with(|| serde_json::Value::Object(Default::default()));
    let meta = meta.as_object_mut().ok_or_else(|| invalid("__metadata__ is not a JSON object".into()))?;
    meta.insert(CHECKSUM_KEY.into(), serde_json::Value::String(checksum(&parsed, data)));
    let mut text = serde_json::to_vec(&header).map_err(|e| invalid(e.to_string()))?;
    // safetensors pads its header with spaces to a multiple of 8 bytes, so the data stays aligned.
    text.resize(text.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + text.len() + data.len());
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(data);
    Ok(out)
}

/// Collects named tensors and string metadata, then writes one safetensors file.
#[derive(Default, Debug)]
pub struct TensorWriter {
    tensors: BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
}

impl TensorWriter {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a tensor; a repeated name is a programming error.
    pub fn add<T: Scalar>(&mut self, name: &str, shape: &[usize], values: &[T]) -> &mut Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            values.len(),
            "tensor {name}: shape {shape:?} for {} values",
            values.len()
        );
        let mut bytes = Vec::with_capacity(std::mem::size_of_val(values));
        for &v in values {
            if T::DTYPE == Dtype::F32 {
                bytes.extend_from_slice(&(v.as_f64() as f32).to_le_bytes());
            } else {
                bytes.extend_from_slice(&v.as_f64().to_le_bytes());
            }
        }
        let old = self.tensors.insert(name.to_string(), (T::DTYPE, shape.to_vec(), bytes));
        assert!(old.is_none(), "tensor {name} added twice");
        self
    }

    /// Adds every parameter of `module` under `prefix` (empty for none).
    pub fn add_module<T: Scalar>(&mut self, prefix: &str, module: &dyn Module<T>) -> &mut Self {
        module.visit_params(&mut |p| {
            self.add(&prefixed(prefix, &p.name), &p.shape, &p.value);
        });
        self
    }

    /// Adds Adam's moments (`<param>.exp_avg`, `<param>.exp_avg_sq`) and its step count.
    pub fn add_adam<T: Scalar>(&mut self, prefix: &str, adam: &Adam<T>, module: &dyn Module<T>) -> &mut Self {
        let mut index = 0;
        module.visit_params(&mut |p| {
            if let (Some(m), Some(v)) = (adam.exp_avg.get(index), adam.exp_avg_sq.get(index)) {
                self.add(&prefixed(prefix, &format!("{}.exp_avg", p.name)), &p.shape, m);
                self.add(&prefixed(prefix, &format!("{}.exp_avg_sq", p.name)), &p.shape, v);
            }
            index += 1;
        });
        self.meta(&prefixed(prefix, "adam.step"), &adam.step.to_string());
        self.meta(&prefixed(prefix, "adam.config"), &serde_json::to_string(&adam.config).expect("config serialises"));
        self
    }

    pub fn meta(&mut self, key: &str, value: &str) -> &mut Self {
        self.metadata.insert(key.to_string(), value.to_string());
        self
    }

    /// The name of the first tensor (by name) holding a NaN or an infinity, if any.
    pub fn first_non_finite(&self) -> Option<&str> {
        self.tensors.iter().find_map(|(name, (dtype, _, bytes))| {
            let finite = match dtype {
                Dtype::F32 => bytes.chunks_exact(4).all(|b| f32::from_le_bytes(b.try_into().unwrap()).is_finite()),
                Dtype::F64 => bytes.chunks_exact(8).all(|b| f64::from_le_bytes(b.try_into().unwrap()).is_finite()),
                _ => true,
            };
            (!finite).then_some(name.as_str())
        })
    }

    /// The file's bytes, with its checksum ([`CHECKSUM_KEY`]) in the metadata.
    pub fn to_bytes(&self) -> Result<Vec<u8>, NnError> {
        let views = self
            .tensors
            .iter()
            .map(|(name, (dtype, shape, bytes))| {
                TensorView::new(*dtype, shape.clone(), bytes)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| NnError::Invalid(format!("tensor {name}: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut meta = self.metadata.clone();
        meta.remove(CHECKSUM_KEY);
        let unsigned = safetensors::serialize(views, Some(meta))
            .map_err(|e| NnError::Invalid(format!("serialising tensors: {e}")))?;
        // The checksum goes into the header of what was just serialised; the data is not
        // serialised a second time.
        reseal(&unsigned)
    }

    /// Writes the file atomically (see [`atomic_write`]).
    pub fn write(&self, path: &Path) -> Result<(), NnError> {
        let bytes = self.to_bytes()?;
        atomic_write(path, &bytes).map_err(|source| NnError::Io { path: path.display().to_string(), source })
    }
}

/// A safetensors file read into memory and validated once.
#[derive(Debug)]
pub struct TensorFile {
    path: String,
    bytes: Vec<u8>,
    data_start: usize,
    index: HashMap<String, (Dtype, Vec<usize>, Range<usize>)>,
    metadata: HashMap<String, String>,
    has_checksum: bool,
}

impl TensorFile {
    pub fn open(path: &Path) -> Result<Self, NnError> {
        let display = path.display().to_string();
        let bytes = fs::read(path).map_err(|source| NnError::Io { path: display.clone(), source })?;
        Self::from_bytes(display, bytes)
    }

    /// Parses bytes as safetensors and checks their checksum if they carry one; `origin` names
    /// them in errors.
    pub fn from_bytes(origin: String, bytes: Vec<u8>) -> Result<Self, NnError> {
        let format = |message: String| NnError::Format { path: origin.clone(), message };
        let (header_len, metadata): (usize, Metadata) =
            SafeTensors::read_metadata(&bytes).map_err(|e| format(e.to_string()))?;
        // `read_metadata` already checks that the offsets cover the data exactly; deserialising
        // checks each tensor's byte count against its shape and dtype.
        SafeTensors::deserialize(&bytes).map_err(|e| format(e.to_string()))?;
        let data_start = 8 + header_len;
        let index = metadata
            .tensors()
            .into_iter()
            .map(|(name, info)| (name, (info.dtype, info.shape.clone(), info.data_offsets.0..info.data_offsets.1)))
            .collect();
        let meta = metadata.metadata().clone().unwrap_or_default();
        let has_checksum = match meta.get(CHECKSUM_KEY) {
            Some(stored) => {
                let computed = checksum(&metadata, &bytes[data_start..]);
                if *stored != computed {
                    return Err(format(format!(
                        "checksum mismatch: the file records {stored}, its contents give {computed}; it changed after \
                         it was written (a flipped bit, a partial copy or an edit) and is refused"
                    )));
                }
                true
            }
            None => false,
        };
        Ok(Self { path: origin, bytes, data_start, index, metadata: meta, has_checksum })
    }

    /// Whether the file carried a checksum, which then matched (a mismatch fails to open).
    pub fn has_checksum(&self) -> bool {
        self.has_checksum
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.index.keys().map(String::as_str)
    }

    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.index.get(name).map(|(_, s, _)| s.as_slice())
    }

    pub fn meta(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    /// The tensor `name` as `T` (f32 and f64 files convert into either), checked for shape
    /// (`None` accepts any) and for NaN or infinite values.
    pub fn get<T: Scalar>(&self, name: &str, shape: Option<&[usize]>) -> Result<Vec<T>, NnError> {
        let values = self.get_raw::<T>(name, shape)?;
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(NnError::NonFinite { path: self.path.clone(), name: name.to_string(), index });
        }
        Ok(values)
    }

    /// As [`TensorFile::get`], but NaN and infinite values pass: for looking at a diverged
    /// network, never for loading one.
    pub fn get_raw<T: Scalar>(&self, name: &str, shape: Option<&[usize]>) -> Result<Vec<T>, NnError> {
        let (dtype, found, range) = self
            .index
            .get(name)
            .ok_or_else(|| NnError::MissingTensor { path: self.path.clone(), name: name.to_string() })?;
        if let Some(expected) = shape {
            if expected != found.as_slice() {
                return Err(NnError::ShapeMismatch {
                    path: self.path.clone(),
                    name: name.to_string(),
                    expected: expected.to_vec(),
                    found: found.clone(),
                });
            }
        }
        let bytes = &self.bytes[self.data_start + range.start..self.data_start + range.end];
        let values: Vec<T> = match dtype {
            Dtype::F32 => {
                bytes.chunks_exact(4).map(|c| T::of(f32::from_le_bytes(c.try_into().unwrap()) as f64)).collect()
            }
            Dtype::F64 => bytes.chunks_exact(8).map(|c| T::of(f64::from_le_bytes(c.try_into().unwrap()))).collect(),
            other => {
                return Err(NnError::DtypeMismatch {
                    path: self.path.clone(),
                    name: name.to_string(),
                    expected: "F32 or F64".into(),
                    found: format!("{other:?}"),
                })
            }
        };
        Ok(values)
    }

    /// Loads every parameter of `module` from `prefix.<name>`, checking names and shapes first so
    /// that a failed load leaves the module unchanged.
    pub fn load_module<T: Scalar>(&self, prefix: &str, module: &mut dyn Module<T>) -> Result<(), NnError> {
        let mut loaded: Vec<Vec<T>> = Vec::new();
        let mut error = None;
        module.visit_params(&mut |p| {
            if error.is_none() {
                match self.get::<T>(&prefixed(prefix, &p.name), Some(&p.shape)) {
                    Ok(v) => loaded.push(v),
                    Err(e) => error = Some(e),
                }
            }
        });
        if let Some(e) = error {
            return Err(e);
        }
        let mut it = loaded.into_iter();
        module.visit_params_mut(&mut |p| p.value = it.next().expect("one tensor per parameter"));
        Ok(())
    }

    /// Like [`TensorFile::load_module`], and also refuses tensors under `prefix` that the module
    /// does not have (a file for another architecture).
    pub fn load_module_strict<T: Scalar>(&self, prefix: &str, module: &mut dyn Module<T>) -> Result<(), NnError> {
        let names: std::collections::HashSet<String> =
            module.param_names().into_iter().map(|n| prefixed(prefix, &n)).collect();
        let scope = if prefix.is_empty() { String::new() } else { format!("{prefix}.") };
        let mut extra: Vec<&String> =
            self.index.keys().filter(|k| k.starts_with(&scope) && !names.contains(*k)).collect();
        extra.sort();
        if let Some(name) = extra.first() {
            return Err(NnError::UnexpectedTensor { path: self.path.clone(), name: (*name).clone() });
        }
        self.load_module(prefix, module)
    }

    /// Restores Adam's moments and step count written by [`TensorWriter::add_adam`].
    pub fn load_adam<T: Scalar>(
        &self,
        prefix: &str,
        adam: &mut Adam<T>,
        module: &dyn Module<T>,
    ) -> Result<(), NnError> {
        let step_key = prefixed(prefix, "adam.step");
        let step = self
            .meta(&step_key)
            .ok_or_else(|| NnError::MissingTensor { path: self.path.clone(), name: step_key.clone() })?
            .parse::<u64>()
            .map_err(|e| NnError::Format { path: self.path.clone(), message: format!("{step_key}: {e}") })?;
        let mut exp_avg = Vec::new();
        let mut exp_avg_sq = Vec::new();
        let mut error = None;
        module.visit_params(&mut |p| {
            if error.is_some() {
                return;
            }
            let m = self.get::<T>(&prefixed(prefix, &format!("{}.exp_avg", p.name)), Some(&p.shape));
            let v = self.get::<T>(&prefixed(prefix, &format!("{}.exp_avg_sq", p.name)), Some(&p.shape));
            match (m, v) {
                (Ok(m), Ok(v)) => {
                    exp_avg.push(m);
                    exp_avg_sq.push(v);
                }
                (Err(e), _) | (_, Err(e)) => error = Some(e),
            }
        });
        if let Some(e) = error {
            return Err(e);
        }
        adam.step = step;
        adam.exp_avg = exp_avg;
        adam.exp_avg_sq = exp_avg_sq;
        Ok(())
    }
}

/// Saves a module's parameters alone, with PyTorch names (a `state_dict` file).
pub fn save_module<T: Scalar>(path: &Path, module: &dyn Module<T>) -> Result<(), NnError> {
    let mut w = TensorWriter::new();
    w.add_module("", module);
    w.write(path)
}

/// Loads a file written by [`save_module`] (or by `safetensors.torch.save_file(m.state_dict())`).
pub fn load_module<T: Scalar>(path: &Path, module: &mut dyn Module<T>) -> Result<(), NnError> {
    TensorFile::open(path)?.load_module_strict("", module)
}
