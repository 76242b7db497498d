//! The serialised form of an [`Mlp`] (sizes, activations, flat parameters; validated on load).

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::*;

/// Serialised form of an [`Mlp`]: sizes, activations and the flat parameters (validated on load).
#[derive(Serialize, Deserialize)]
#[serde(bound = "")]
pub(super) struct MlpRepr<T: Scalar> {
    sizes: Vec<usize>,
    hidden: Activation,
    output: Activation,
    params: Vec<T>,
}

impl<T: Scalar> Serialize for Mlp<T> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        MlpRepr {
            sizes: self.sizes(),
            hidden: self.hidden,
            output: self.output,
            params: self.flat_params(),
        }
        .serialize(s)
    }
}

impl<'de, T: Scalar> Deserialize<'de> for Mlp<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let r = MlpRepr::<T>::deserialize(d)?;
        if r.sizes.len() < 2 {
            return Err(serde::de::Error::custom("Mlp needs at least two sizes"));
        }
        // Check the sizes against the parameters before allocating: corrupt sizes must be an
        // error, not an overflow or a huge allocation.
        let count = r.sizes.windows(2).try_fold(0usize, |n, w| {
            w[0].checked_mul(w[1])
                .and_then(|weights| weights.checked_add(w[1]))
                .and_then(|layer| n.checked_add(layer))
        });
        if count != Some(r.params.len()) {
            return Err(serde::de::Error::custom(format!(
                "Mlp sizes {:?} do not match its {} parameters",
                r.sizes,
                r.params.len()
            )));
        }
        let mut m = Mlp::new(&r.sizes, r.hidden, r.output);
        m.load_flat(&r.params).map_err(serde::de::Error::custom)?;
        Ok(m)
    }
}

pub(super) mod serde_dmatrix {
    use super::Scalar;
    use nalgebra::DMatrix;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<T: Scalar, S: Serializer>(m: &DMatrix<T>, s: S) -> Result<S::Ok, S::Error> {
        (m.nrows(), m.ncols(), m.as_slice()).serialize(s)
    }

    pub fn deserialize<'de, T: Scalar, D: Deserializer<'de>>(d: D) -> Result<DMatrix<T>, D::Error> {
        let (r, c, v): (usize, usize, Vec<T>) = Deserialize::deserialize(d)?;
        if r.checked_mul(c) != Some(v.len()) {
            return Err(serde::de::Error::custom(
                "matrix data length != rows * cols",
            ));
        }
        Ok(DMatrix::from_vec(r, c, v))
    }
}

pub(super) mod serde_dvector {
    use super::Scalar;
    use nalgebra::DVector;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<T: Scalar, S: Serializer>(v: &DVector<T>, s: S) -> Result<S::Ok, S::Error> {
        v.as_slice().serialize(s)
    }

    pub fn deserialize<'de, T: Scalar, D: Deserializer<'de>>(d: D) -> Result<DVector<T>, D::Error> {
        let v: Vec<T> = Deserialize::deserialize(d)?;
        Ok(DVector::from_vec(v))
    }
}
