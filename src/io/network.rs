//! Trained networks on disk: the weights as safetensors (`NAME.safetensors`, the format
//! candle and PyTorch read), the normalisation as `NAME.norm.json` and the marker model as
//! `NAME.model.toml` beside them; each file written beside its target and renamed into place.

use super::IoError;
use super::atomic::write_atomic;
use crate::model::network::{NetworkData, Normalisation};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::path::{Path, PathBuf};

fn beside(path: &Path, ext: &str) -> PathBuf {
    path.with_extension(ext)
}

/// Writes `net` at `path` (`.safetensors`) with its two companion files.
pub fn save(path: &Path, net: &NetworkData) -> Result<(), IoError> {
    let bytes: Vec<Vec<u8>> = net
        .tensors
        .iter()
        .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
        .collect();
    let views = net
        .tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), b)| {
            TensorView::new(Dtype::F32, shape.clone(), b)
                .map(|v| (name.clone(), v))
                .map_err(|e| IoError::format(path, format!("weight \"{name}\": {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let file =
        safetensors::serialize(views, None).map_err(|e| IoError::format(path, e.to_string()))?;
    write_atomic(path, false, |w| w.write_all(&file))?;
    let norm = serde_json::to_vec(&net.norm).map_err(|e| IoError::format(path, e.to_string()))?;
    write_atomic(&beside(path, "norm.json"), false, |w| w.write_all(&norm))?;
    write_atomic(&beside(path, "model.toml"), false, |w| {
        w.write_all(net.model_toml.as_bytes())
    })?;
    Ok(())
}

/// Reads a network [`save`] wrote (the weights and the normalisation; the model file is
/// for people).
pub fn load(path: &Path) -> Result<NetworkData, IoError> {
    let bytes = super::read_bytes(path)?;
    let file = SafeTensors::deserialize(&bytes)
        .map_err(|e| IoError::format(path, format!("not a safetensors file: {e}")))?;
    let mut tensors = Vec::new();
    for (name, view) in file.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(IoError::format(
                path,
                format!("weight \"{name}\" is {:?}, expected F32", view.dtype()),
            ));
        }
        let values: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.push((name, view.shape().to_vec(), values));
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let norm_path = beside(path, "norm.json");
    let text = std::fs::read(&norm_path).map_err(|e| IoError::os(&norm_path, e))?;
    let norm: Normalisation =
        serde_json::from_slice(&text).map_err(|e| IoError::format(&norm_path, e.to_string()))?;
    let model_path = beside(path, "model.toml");
    let model_toml = std::fs::read_to_string(&model_path).unwrap_or_default();
    Ok(NetworkData {
        tensors,
        norm,
        model_toml,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_network_round_trips_and_a_broken_one_is_an_error_naming_it() {
        let net = NetworkData {
            tensors: vec![
                ("m0.l1.bias".into(), vec![2], vec![0.5, -1.25]),
                (
                    "m0.l1.weight".into(),
                    vec![2, 3],
                    vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5],
                ),
            ],
            norm: Normalisation {
                n_in: 3,
                members: 1,
                x_mean: vec![0.0; 3],
                x_std: vec![1.0; 3],
                y_mean: vec![0.0; 3],
                y_std: vec![1.0; 3],
                validation_loss: 0.25,
                validation_median_mm: Some(3.5),
                epochs: 7,
                samples: 100,
            },
            model_toml: "name = \"x\"\n".into(),
        };
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("knee.safetensors");
        save(&path, &net).unwrap();
        assert_eq!(load(&path).unwrap(), net);
        std::fs::write(&path, b"garbage").unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(
            e.contains("knee.safetensors") && e.contains("not a safetensors"),
            "{e}"
        );
        let e = load(&dir.path().join("none.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("none.safetensors"), "{e}");
    }
}
