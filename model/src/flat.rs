//! The flat parameter layout: one `f32` slice holding a list of named tensors in a fixed order,
//! identified by a hash of the names and shapes so that a reader built for another layout refuses
//! the slice instead of misreading it.

use candle_core::{Tensor, Var};

use crate::{ModelError, Result};

/// Names and shapes of a parameter set, in slice order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FlatLayout {
    entries: Vec<(String, Vec<usize>)>,
}

impl FlatLayout {
    /// The layout of `vars`, in the order given.
    pub fn of<'a>(vars: impl IntoIterator<Item = (&'a str, &'a Var)>) -> Self {
        Self {
            entries: vars
                .into_iter()
                .map(|(n, v)| (n.to_owned(), v.dims().to_vec()))
                .collect(),
        }
    }

    /// The layout of named tensors of the given shapes, in the order given (for parameter sets
    /// that are not candle variables, such as a Q table).
    pub fn of_shapes(entries: Vec<(String, Vec<usize>)>) -> Self {
        Self { entries }
    }

    /// The names and shapes, in slice order.
    pub fn entries(&self) -> impl Iterator<Item = (&str, &[usize])> {
        self.entries.iter().map(|(n, s)| (n.as_str(), s.as_slice()))
    }

    /// Total number of floats.
    pub fn len(&self) -> usize {
        self.entries
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Whether the layout holds no parameter.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// FNV-1a hash of every name and shape, in order.
    pub fn hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0100_0000_01b3);
            }
        };
        for (name, shape) in &self.entries {
            eat(name.as_bytes());
            eat(&[0]);
            for d in shape {
                eat(&(*d as u64).to_le_bytes());
            }
            eat(&[0xff]);
        }
        h
    }
}

/// Appends the values of `vars` to `out`, in order.
pub fn export<'a>(vars: impl IntoIterator<Item = &'a Var>, out: &mut Vec<f32>) -> Result<()> {
    for v in vars {
        out.extend(v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(())
}

/// Sets `vars` (which must follow `layout`) from a parameter set the learner published, refusing
/// one whose header names another layout, length or version (what every reader does).
pub fn import_published<'a>(
    layout: &FlatLayout,
    vars: impl IntoIterator<Item = &'a Var>,
    header: &cash_proto::ParamsHeader,
    flat: &[f32],
) -> Result<()> {
    header.validate(layout.hash(), layout.len(), flat.len())?;
    import(layout, vars, flat)
}

/// Sets `vars` (which must follow `layout`) from `flat`, refusing a wrong length or non-finite
/// values before anything is changed.
pub fn import<'a>(
    layout: &FlatLayout,
    vars: impl IntoIterator<Item = &'a Var>,
    flat: &[f32],
) -> Result<()> {
    if flat.len() != layout.len() {
        return Err(ModelError::Layout(format!(
            "slice has {} floats, layout needs {}",
            flat.len(),
            layout.len()
        )));
    }
    if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
        return Err(ModelError::Layout(format!(
            "value {} at index {i} is not finite; parameters left unchanged",
            flat[i]
        )));
    }
    let mut offset = 0;
    for v in vars {
        let n = v.elem_count();
        let t = Tensor::from_slice(&flat[offset..offset + n], v.dims(), v.device())?;
        v.set(&t)?;
        offset += n;
    }
    Ok(())
}
