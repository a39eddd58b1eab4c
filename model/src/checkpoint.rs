//! Checkpoints: named tensors and a JSON counters document in one safetensors file, written
//! atomically (temporary file, fsync, rename, fsync of the directory) and checked on load
//! against a checksum of its tensor data, so a process killed mid-write never leaves a file that
//! loads, and a damaged file is reported instead of being used.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use cash_proto::process::write_atomically;
use safetensors::tensor::{Dtype, TensorView};

use crate::{ModelError, Result};

const FORMAT: &str = "cash-rl-checkpoint-1";

/// What a checkpoint holds.
#[derive(Debug)]
pub struct Checkpoint {
    /// Tensors by name.
    pub tensors: HashMap<String, Tensor>,
    /// The counters document.
    pub counters: serde_json::Value,
}

impl Checkpoint {
    /// Each actor's env steps the learner had taken in when this checkpoint was written (the
    /// counters' `actor_env_steps`; empty when absent).
    pub fn actor_env_steps(&self) -> Vec<u64> {
        self.counters["actor_env_steps"]
            .as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_u64).collect())
            .unwrap_or_default()
    }
}

fn err(file: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        file: file.display().to_string(),
        message: message.into(),
    }
}

fn fnv1a(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h ^= u64::from(b);
        *h = h.wrapping_mul(0x0100_0000_01b3);
    }
}

/// Writes `tensors` and `counters` to `path` atomically.
pub fn save(path: &Path, tensors: &[(String, Tensor)], counters: &serde_json::Value) -> Result<()> {
    let mut sorted: Vec<(&String, Vec<u8>, Vec<usize>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let values = t
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        sorted.push((name, bytes, t.dims().to_vec()));
    }
    // safetensors stores tensors sorted by name; hash in that order.
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut checksum = 0xcbf2_9ce4_8422_2325u64;
    for (name, bytes, _) in &sorted {
        fnv1a(&mut checksum, name.as_bytes());
        fnv1a(&mut checksum, bytes);
    }
    let views = sorted
        .iter()
        .map(|(n, b, s)| {
            Ok((
                (*n).clone(),
                TensorView::new(Dtype::F32, s.clone(), b).map_err(|e| err(path, e.to_string()))?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let metadata = HashMap::from([
        ("format".to_owned(), FORMAT.to_owned()),
        ("counters".to_owned(), counters.to_string()),
        ("checksum".to_owned(), format!("{checksum:016x}")),
    ]);
    let bytes = safetensors::tensor::serialize(views, Some(metadata))
        .map_err(|e| err(path, e.to_string()))?;
    write_atomically(path, &bytes).map_err(|e| err(path, format!("write failed: {e}")))
}

impl Checkpoint {
    /// The tensors `layout` names, in its order, as one flat parameter set (what the learner
    /// would publish from this state), refusing a missing tensor or one of another shape.
    pub fn flat(&self, layout: &crate::flat::FlatLayout) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(layout.len());
        for (name, dims) in layout.entries() {
            let t = self
                .tensors
                .get(name)
                .ok_or_else(|| ModelError::Layout(format!("checkpoint lacks tensor {name}")))?;
            if t.dims() != dims {
                return Err(ModelError::Layout(format!(
                    "tensor {name} has shape {:?}, expected {dims:?}",
                    t.dims()
                )));
            }
            out.extend(t.flatten_all()?.to_vec1::<f32>()?);
        }
        Ok(out)
    }

    /// Sets every named variable from the tensor of the same name, refusing a missing tensor or
    /// one of another shape (naming it) before the caller goes on.
    pub fn restore_vars(&self, named: &[(String, candle_core::Var)]) -> Result<()> {
        for (name, var) in named {
            let t = self
                .tensors
                .get(name)
                .ok_or_else(|| ModelError::Layout(format!("checkpoint lacks tensor {name}")))?;
            if t.dims() != var.dims() {
                return Err(ModelError::Layout(format!(
                    "tensor {name} has shape {:?}, expected {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(t)?;
        }
        Ok(())
    }
}

/// Reads and verifies a checkpoint written by [`save`].
pub fn load(path: &Path) -> Result<Checkpoint> {
    let bytes = std::fs::read(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| err(path, format!("corrupt: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| err(path, format!("corrupt: {e}")))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(err(path, format!("not a {FORMAT} file")));
    }
    let mut names: Vec<String> = st.names().into_iter().map(str::to_owned).collect();
    names.sort();
    let mut checksum = 0xcbf2_9ce4_8422_2325u64;
    let mut tensors = HashMap::new();
    for name in names {
        let view = st
            .tensor(&name)
            .map_err(|e| err(path, format!("tensor {name}: {e}")))?;
        if view.dtype() != Dtype::F32 {
            return Err(err(
                path,
                format!("tensor {name} is {:?}, expected F32", view.dtype()),
            ));
        }
        fnv1a(&mut checksum, name.as_bytes());
        fnv1a(&mut checksum, view.data());
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.insert(name, Tensor::from_vec(values, view.shape(), &Device::Cpu)?);
    }
    let expected = meta.get("checksum").cloned().unwrap_or_default();
    if expected != format!("{checksum:016x}") {
        return Err(err(path, "checksum mismatch: the file is damaged"));
    }
    let counters = meta
        .get("counters")
        .ok_or_else(|| err(path, "counters missing"))
        .and_then(|c| serde_json::from_str(c).map_err(|e| err(path, format!("counters: {e}"))))?;
    Ok(Checkpoint { tensors, counters })
}

/// Checkpoint files `<stem>-<number>.safetensors` in `dir`, newest (highest number) first.
pub fn list(dir: &Path, stem: &str) -> Vec<(u64, PathBuf)> {
    let mut found = Vec::new();
    let prefix = format!("{stem}-");
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let number = name
                .strip_prefix(&prefix)
                .and_then(|rest| rest.strip_suffix(".safetensors"))
                .and_then(|n| n.parse::<u64>().ok());
            if let Some(n) = number {
                found.push((n, entry.path()));
            }
        }
    }
    found.sort_by_key(|f| std::cmp::Reverse(f.0));
    found
}

/// Path of checkpoint `number` of `stem` in `dir`.
pub fn path_of(dir: &Path, stem: &str, number: u64) -> PathBuf {
    dir.join(format!("{stem}-{number:010}.safetensors"))
}

/// The newest checkpoint of `stem` in `dir` that loads, with the errors of newer ones that did not.
pub fn latest_valid(dir: &Path, stem: &str) -> (Option<(PathBuf, Checkpoint)>, Vec<ModelError>) {
    let mut skipped = Vec::new();
    for (_, path) in list(dir, stem) {
        match load(&path) {
            Ok(c) => return (Some((path, c)), skipped),
            Err(e) => skipped.push(e),
        }
    }
    (None, skipped)
}

/// A run's learner checkpoint, for the tools that read one: `file` when named, else the newest
/// valid one of `run_dir/checkpoints`; with the errors of the newer ones skipped as damaged.
pub fn of_run(
    run_dir: &Path,
    file: Option<&Path>,
) -> Result<(PathBuf, Checkpoint, Vec<ModelError>)> {
    if let Some(f) = file {
        return Ok((f.to_path_buf(), load(f)?, Vec::new()));
    }
    let dir = run_dir.join("checkpoints");
    match latest_valid(&dir, "learner") {
        (Some((path, c)), skipped) => Ok((path, c, skipped)),
        (None, _) => Err(err(&dir, "no valid learner checkpoint")),
    }
}

/// Deletes all but the newest `keep` checkpoints of `stem` in `dir`.
pub fn prune(dir: &Path, stem: &str, keep: usize) -> std::io::Result<()> {
    for (_, path) in list(dir, stem).into_iter().skip(keep) {
        std::fs::remove_file(path)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<(String, Tensor)> {
        vec![
            (
                "b".into(),
                Tensor::new(&[1.0f32, 2.0, 3.0], &Device::Cpu).unwrap(),
            ),
            (
                "a".into(),
                Tensor::new(&[[4.0f32], [5.0]], &Device::Cpu).unwrap(),
            ),
        ]
    }

    #[test]
    fn round_trip_and_newest_first() {
        let dir = tempfile::tempdir().unwrap();
        let counters = serde_json::json!({"updates": 7});
        save(&path_of(dir.path(), "learner", 1), &sample(), &counters).unwrap();
        save(
            &path_of(dir.path(), "learner", 2),
            &sample(),
            &serde_json::json!({"updates": 9}),
        )
        .unwrap();
        let (found, skipped) = latest_valid(dir.path(), "learner");
        let (path, c) = found.unwrap();
        assert!(skipped.is_empty());
        assert!(path.ends_with("learner-0000000002.safetensors"));
        assert_eq!(c.counters["updates"], 9);
        assert_eq!(c.tensors["a"].dims(), &[2, 1]);
        assert_eq!(
            c.tensors["b"].to_vec1::<f32>().unwrap(),
            vec![1.0, 2.0, 3.0]
        );
        prune(dir.path(), "learner", 1).unwrap();
        assert_eq!(list(dir.path(), "learner").len(), 1);
    }

    #[test]
    fn damaged_files_are_reported_and_the_previous_one_is_used() {
        let dir = tempfile::tempdir().unwrap();
        save(
            &path_of(dir.path(), "learner", 1),
            &sample(),
            &serde_json::json!({"updates": 1}),
        )
        .unwrap();
        let newest = path_of(dir.path(), "learner", 2);
        save(&newest, &sample(), &serde_json::json!({"updates": 2})).unwrap();
        // Flip one byte of tensor data: safetensors still parses it, the checksum does not match.
        let mut bytes = std::fs::read(&newest).unwrap();
        let last = bytes.len() - 1;
        bytes[last] ^= 0x40;
        std::fs::write(&newest, &bytes).unwrap();
        let e = load(&newest).unwrap_err().to_string();
        assert!(e.contains("checksum mismatch"), "{e}");
        // A truncated file (a kill mid-write without the rename) does not parse at all.
        let third = path_of(dir.path(), "learner", 3);
        std::fs::write(&third, &bytes[..bytes.len() / 2]).unwrap();
        let (found, skipped) = latest_valid(dir.path(), "learner");
        assert_eq!(found.unwrap().1.counters["updates"], 1);
        assert_eq!(skipped.len(), 2);
        assert!(
            skipped[0].to_string().contains("learner-0000000003"),
            "{}",
            skipped[0]
        );
    }
}
