//! A dataset's frame columns in memory and their Arrow types.

use super::*;
use anyhow::{anyhow, bail, ensure, Context, Result};
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int64Type};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array,
    Int64Array, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use std::collections::BTreeMap;
use std::sync::Arc;

/// One feature's values over a run of frames.
#[derive(Clone, Debug, PartialEq)]
pub enum Col {
    /// Encoded image bytes (PNG or JPEG) per frame.
    Image(Vec<Vec<u8>>),
    /// `width` values per frame, row-major.
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl Col {
    pub fn empty(f: &Feature) -> Result<Col> {
        Ok(match f.dtype.as_str() {
            "image" => Col::Image(Vec::new()),
            "float32" => Col::F32(Vec::new()),
            "float64" => Col::F64(Vec::new()),
            "int64" => Col::I64(Vec::new()),
            "bool" => Col::Bool(Vec::new()),
            "video" => bail!("video features are not read (export without --video)"),
            d => bail!("dtype {d:?} is not supported"),
        })
    }

    pub(super) fn append(&mut self, other: Col) {
        match (self, other) {
            (Col::Image(a), Col::Image(b)) => a.extend(b),
            (Col::F32(a), Col::F32(b)) => a.extend(b),
            (Col::F64(a), Col::F64(b)) => a.extend(b),
            (Col::I64(a), Col::I64(b)) => a.extend(b),
            (Col::Bool(a), Col::Bool(b)) => a.extend(b),
            _ => unreachable!("columns of one feature share a type"),
        }
    }

    /// The values as f64 (numeric columns).
    pub fn as_f64(&self) -> Vec<f64> {
        match self {
            Col::F32(v) => v.iter().map(|&x| x as f64).collect(),
            Col::F64(v) => v.clone(),
            Col::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Col::Bool(v) => v.iter().map(|&x| x as u8 as f64).collect(),
            Col::Image(_) => Vec::new(),
        }
    }
}

/// A run of frames: every feature's column, each with the same number of rows.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frames {
    pub cols: BTreeMap<String, Col>,
    pub rows: usize,
}

impl Frames {
    pub fn col(&self, key: &str) -> Option<&Col> {
        self.cols.get(key)
    }
    pub fn f32s(&self, key: &str) -> Option<&[f32]> {
        match self.cols.get(key)? {
            Col::F32(v) => Some(v),
            _ => None,
        }
    }
    pub fn f64s(&self, key: &str) -> Option<&[f64]> {
        match self.cols.get(key)? {
            Col::F64(v) => Some(v),
            _ => None,
        }
    }
    pub fn i64s(&self, key: &str) -> Option<&[i64]> {
        match self.cols.get(key)? {
            Col::I64(v) => Some(v),
            _ => None,
        }
    }
    pub fn images(&self, key: &str) -> Option<&[Vec<u8>]> {
        match self.cols.get(key)? {
            Col::Image(v) => Some(v),
            _ => None,
        }
    }
}

pub(super) fn item_field(dt: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dt, true))
}

pub(super) fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

pub(super) fn arrow_type(f: &Feature) -> Result<DataType> {
    let base = match f.dtype.as_str() {
        "image" => return Ok(DataType::Struct(image_fields())),
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "int64" => DataType::Int64,
        "bool" => DataType::Boolean,
        d => bail!("dtype {d:?} is not supported"),
    };
    ensure!(
        f.shape.len() == 1,
        "shape {:?}: only scalars and vectors are supported",
        f.shape
    );
    Ok(if f.shape == [1] {
        base
    } else {
        DataType::FixedSizeList(item_field(base), f.shape[0] as i32)
    })
}

/// The arrow schema of the frame table, in the features' (sorted) order.
pub fn frame_schema(features: &BTreeMap<String, Feature>) -> Result<Arc<Schema>> {
    let mut fields = Vec::new();
    for (k, f) in features {
        fields.push(Field::new(
            k,
            arrow_type(f).with_context(|| format!("feature {k}"))?,
            true,
        ));
    }
    Ok(Arc::new(Schema::new(fields)))
}

pub(super) fn to_arrow(f: &Feature, c: &Col) -> Result<ArrayRef> {
    let list = |values: ArrayRef| -> Result<ArrayRef> {
        if f.shape == [1] {
            Ok(values)
        } else {
            let dt = values.data_type().clone();
            Ok(Arc::new(FixedSizeListArray::try_new(
                item_field(dt),
                f.shape[0] as i32,
                values,
                None,
            )?))
        }
    };
    Ok(match c {
        Col::Image(v) => {
            let bytes = BinaryArray::from_iter_values(v.iter());
            let paths = StringArray::new_null(v.len());
            Arc::new(StructArray::try_new(
                image_fields(),
                vec![Arc::new(bytes), Arc::new(paths)],
                None,
            )?)
        }
        Col::F32(v) => list(Arc::new(Float32Array::from(v.clone())))?,
        Col::F64(v) => list(Arc::new(Float64Array::from(v.clone())))?,
        Col::I64(v) => list(Arc::new(Int64Array::from(v.clone())))?,
        Col::Bool(v) => list(Arc::new(BooleanArray::from(v.clone())))?,
    })
}

/// The values of one arrow column as `f`'s column, checking type and shape.
pub(super) fn from_arrow(f: &Feature, a: &dyn Array) -> Result<Col> {
    if f.is_image() {
        let s = a
            .as_struct_opt()
            .ok_or_else(|| anyhow!("is {}, not an image struct {{bytes, path}}", a.data_type()))?;
        let bytes = s
            .column_by_name("bytes")
            .ok_or_else(|| anyhow!("image struct without bytes"))?;
        let mut out = Vec::with_capacity(a.len());
        let get = |i: usize| -> Option<Vec<u8>> {
            if let Some(b) = bytes.as_binary_opt::<i32>() {
                (!b.is_null(i)).then(|| b.value(i).to_vec())
            } else if let Some(b) = bytes.as_binary_opt::<i64>() {
                (!b.is_null(i)).then(|| b.value(i).to_vec())
            } else {
                None
            }
        };
        for i in 0..a.len() {
            out.push(get(i).ok_or_else(|| {
                anyhow!("row {i} has no image bytes (images stored as paths are not read)")
            })?);
        }
        return Ok(Col::Image(out));
    }
    let width = f.width();
    // A plain column for shape [1]; a fixed-size or variable list of `width` otherwise.
    let values: ArrayRef = if f.shape == [1]
        && !matches!(
            a.data_type(),
            DataType::FixedSizeList(..) | DataType::List(_)
        ) {
        arrow_array::make_array(a.to_data())
    } else if let Some(l) = a.as_fixed_size_list_opt() {
        ensure!(
            l.value_length() as usize == width,
            "has {} values per frame; meta/info.json says shape {:?}",
            l.value_length(),
            f.shape
        );
        l.values().slice(l.offset() * width, l.len() * width)
    } else if let Some(l) = a.as_list_opt::<i32>() {
        for i in 0..l.len() {
            ensure!(
                l.value_length(i) as usize == width,
                "row {i} has {} values; meta/info.json says shape {:?}",
                l.value_length(i),
                f.shape
            );
        }
        let off = l.value_offsets()[0] as usize;
        l.values().slice(off, l.len() * width)
    } else {
        bail!(
            "is {}; meta/info.json says {} of shape {:?}",
            a.data_type(),
            f.dtype,
            f.shape
        )
    };
    ensure!(
        values.null_count() == 0,
        "holds null values (a {} feature of shape {:?} has none)",
        f.dtype,
        f.shape
    );
    let wrong = || {
        anyhow!(
            "holds {} values; meta/info.json says {}",
            values.data_type(),
            f.dtype
        )
    };
    Ok(match f.dtype.as_str() {
        "float32" => Col::F32(
            values
                .as_primitive_opt::<Float32Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "float64" => Col::F64(
            values
                .as_primitive_opt::<Float64Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "int64" => Col::I64(
            values
                .as_primitive_opt::<Int64Type>()
                .ok_or_else(wrong)?
                .values()
                .to_vec(),
        ),
        "bool" => Col::Bool(
            values
                .as_boolean_opt()
                .ok_or_else(wrong)?
                .iter()
                .map(|b| b.unwrap_or(false))
                .collect(),
        ),
        d => bail!("dtype {d:?} is not supported"),
    })
}
