//! A `VarBuilder` backend that reads each tensor from the safetensors files
//! only when a layer asks for it, converts it and hands it over. A 7B
//! checkpoint is 15-32 GB; reading it all first, as
//! [`crate::models::load_weights`] does for the small families, would hold it
//! next to the converted weights. Here at most one source tensor is in memory
//! at a time.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

use crate::models::{ModelError, Result, weight_files};

struct Entry {
    file: usize,
    dtype: DType,
    shape: Vec<usize>,
    /// Absolute byte range in the file.
    start: u64,
    len: usize,
}

pub(crate) struct LazySafetensors {
    files: Vec<PathBuf>,
    entries: HashMap<String, Entry>,
}

/// The checkpoint in `dir` (single file or sharded) behind a `VarBuilder`
/// that yields `dtype` tensors on `device`.
pub(crate) fn lazy_weights(
    dir: &Path,
    device: &Device,
    dtype: DType,
) -> Result<VarBuilder<'static>> {
    Ok(VarBuilder::from_backend(
        Box::new(LazySafetensors::open(dir)?),
        dtype,
        device.clone(),
    ))
}

fn read_header(path: &Path, file: usize, entries: &mut HashMap<String, Entry>) -> Result<()> {
    let bad = |message: String| ModelError::Config {
        path: path.to_path_buf(),
        message,
    };
    let io = |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = File::open(path).map_err(io)?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len).map_err(io)?;
    let header_len = u64::from_le_bytes(len);
    if header_len > 100 << 20 {
        return Err(bad(format!("safetensors header of {header_len} bytes")));
    }
    let mut header = vec![0u8; header_len as usize];
    f.read_exact(&mut header).map_err(io)?;
    let header: HashMap<String, serde_json::Value> =
        serde_json::from_slice(&header).map_err(|source| ModelError::Json {
            path: path.to_path_buf(),
            source,
        })?;
    let data_start = 8 + header_len;
    for (name, info) in header {
        if name == "__metadata__" {
            continue;
        }
        let dtype = match info.get("dtype").and_then(|d| d.as_str()) {
            Some("F32") => DType::F32,
            Some("F16") => DType::F16,
            Some("BF16") => DType::BF16,
            Some("F64") => DType::F64,
            Some("I64") => DType::I64,
            Some("I32") => DType::I32,
            Some("U32") => DType::U32,
            Some("U8") => DType::U8,
            other => return Err(bad(format!("tensor `{name}` has dtype {other:?}"))),
        };
        let shape: Option<Vec<usize>> = info.get("shape").and_then(|s| {
            s.as_array()?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect()
        });
        let offsets: Option<Vec<u64>> = info
            .get("data_offsets")
            .and_then(|o| o.as_array()?.iter().map(|v| v.as_u64()).collect());
        let (Some(shape), Some(&[begin, end])) = (shape, offsets.as_deref()) else {
            return Err(bad(format!("tensor `{name}` has no shape or data_offsets")));
        };
        let len = (end - begin.min(end)) as usize;
        if len != shape.iter().product::<usize>() * dtype.size_in_bytes() {
            return Err(bad(format!(
                "tensor `{name}`: {len} bytes for {shape:?} {dtype:?}"
            )));
        }
        entries.insert(
            name,
            Entry {
                file,
                dtype,
                shape,
                start: data_start + begin,
                len,
            },
        );
    }
    Ok(())
}

impl LazySafetensors {
    /// The tensor index of the checkpoint in `dir` (headers only).
    pub fn open(dir: &Path) -> Result<Self> {
        let files = weight_files(dir)?;
        let mut entries = HashMap::new();
        for (index, file) in files.iter().enumerate() {
            read_header(file, index, &mut entries)?;
        }
        Ok(Self { files, entries })
    }

    /// Names of every tensor.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    fn read(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let entry = self
            .entries
            .get(name)
            .ok_or_else(|| candle_core::Error::CannotFindTensor {
                path: name.to_string(),
            })?;
        let mut f = File::open(&self.files[entry.file])?;
        f.seek(SeekFrom::Start(entry.start))?;
        let mut bytes = vec![0u8; entry.len];
        f.read_exact(&mut bytes)?;
        let t = Tensor::from_raw_buffer(&bytes, entry.dtype, &entry.shape, &Device::Cpu)?;
        drop(bytes);
        t.to_dtype(dtype)?.to_device(dev)
    }
}

impl SimpleBackend for LazySafetensors {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(entry) = self.entries.get(name)
            && entry.shape != s.dims()
        {
            candle_core::bail!(
                "tensor `{name}` has shape {:?}, expected {:?}",
                entry.shape,
                s.dims()
            );
        }
        self.read(name, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.read(name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensors_are_read_one_by_one_and_converted() {
        let dir = std::env::temp_dir().join(format!("lazy-weights-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let a = Tensor::new(&[[1.5f32, -2.0], [0.25, 3.0]], &Device::Cpu).unwrap();
        let b = Tensor::new(&[7i64, 8, 9], &Device::Cpu).unwrap();
        candle_core::safetensors::save(
            &HashMap::from([("x.a".to_string(), a.clone()), ("b".to_string(), b)]),
            dir.join("model.safetensors"),
        )
        .unwrap();
        let vb = lazy_weights(&dir, &Device::Cpu, DType::BF16).unwrap();
        let got = vb.pp("x").get((2, 2), "a").unwrap();
        assert_eq!(got.dtype(), DType::BF16);
        assert_eq!(
            got.to_dtype(DType::F32).unwrap().to_vec2::<f32>().unwrap(),
            a.to_vec2::<f32>().unwrap()
        );
        assert!(vb.contains_tensor("b"));
        assert!(vb.pp("x").get((4, 1), "a").is_err());
        assert!(vb.get(1, "missing").is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
