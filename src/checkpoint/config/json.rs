//! Reading the JSON files: lenient accessors for the Hugging Face `config.json`, and the
//! strict `tacfilm.json` schema (a misspelt key is an error naming it).

use super::*;
use anyhow::{anyhow, ensure, Context, Result};
use serde::de::{self, Deserializer, MapAccess, SeqAccess, Visitor};
use serde::Deserialize;
use serde_json::Value;
use std::marker::PhantomData;
use std::path::Path;

// ---- reading JSON ----

pub(super) fn read_json(path: &Path) -> Result<Value> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", path.display()))
}

/// A JSON value for an error line: compact, cut at 40 characters.
pub(super) fn show(v: &Value) -> String {
    let s = match v.as_f64() {
        // `1e39`, not serde's `1e+39`.
        Some(x) if v.is_f64() => num(x),
        _ => v.to_string(),
    };
    if s.chars().count() > 40 {
        format!("{}…", s.chars().take(40).collect::<String>())
    } else {
        s
    }
}

/// The field path of a `file: path` location.
pub(super) fn path_of(at: &str) -> &str {
    at.split_once(": ").map_or(at, |(_, p)| p)
}

pub(super) fn as_usize(v: &Value, at: &str) -> Result<usize> {
    v.as_u64()
        .and_then(|x| usize::try_from(x).ok())
        .ok_or_else(|| anyhow!("{at} = {} is not a non-negative integer", show(v)))
}

pub(super) fn as_f64(v: &Value, at: &str) -> Result<f64> {
    v.as_f64()
        .ok_or_else(|| anyhow!("{at} = {} is not a number", show(v)))
}

/// A JSON object of `config.json` being read: OpenVLA-OFT's file, so keys this runtime does not
/// use are passed over. A missing field takes its documented default; a field that is present
/// must have the right type (`null` included), never silently falling back.
pub(super) struct Obj<'a> {
    pub(super) map: &'a serde_json::Map<String, Value>,
    pub(super) file: String,
    pub(super) path: String,
}

impl<'a> Obj<'a> {
    pub(super) fn root(file: &str, path: &str, v: &'a Value) -> Result<Self> {
        let map = v.as_object().ok_or_else(|| {
            if path.is_empty() {
                anyhow!("{file} is not a JSON object")
            } else {
                anyhow!("{file}: {path} = {} is not an object", show(v))
            }
        })?;
        Ok(Obj {
            map,
            file: file.to_string(),
            path: path.to_string(),
        })
    }

    pub(super) fn name(&self, k: &str) -> String {
        if self.path.is_empty() {
            k.to_string()
        } else {
            format!("{}.{k}", self.path)
        }
    }

    /// `file: path.k`, the location of field `k` in error lines.
    pub(super) fn at(&self, k: &str) -> String {
        format!("{}: {}", self.file, self.name(k))
    }

    /// `file: path`, this object's location.
    pub(super) fn here(&self) -> String {
        format!("{}: {}", self.file, self.path)
    }

    pub(super) fn get(&self, k: &str) -> Option<&'a Value> {
        self.map.get(k)
    }

    pub(super) fn child(&self, k: &str) -> Result<Option<Obj<'a>>> {
        self.get(k)
            .map(|v| Obj::root(&self.file, &self.name(k), v))
            .transpose()
    }

    pub(super) fn usize_opt(&self, k: &str) -> Result<Option<usize>> {
        self.get(k).map(|v| as_usize(v, &self.at(k))).transpose()
    }

    pub(super) fn usize_or(&self, k: &str, def: usize) -> Result<usize> {
        Ok(self.usize_opt(k)?.unwrap_or(def))
    }

    pub(super) fn f64_or(&self, k: &str, def: f64) -> Result<f64> {
        Ok(self
            .get(k)
            .map(|v| as_f64(v, &self.at(k)))
            .transpose()?
            .unwrap_or(def))
    }

    pub(super) fn array(&self, k: &str) -> Result<Option<&'a Vec<Value>>> {
        self.get(k)
            .map(|v| {
                v.as_array()
                    .ok_or_else(|| anyhow!("{} = {} is not an array", self.at(k), show(v)))
            })
            .transpose()
    }
}

// ---- tacfilm.json ----
//
// The one file of the checkpoint this project defines, so it is read strictly: every key must
// be one of the schema's (a typo such as `placment` is an error naming the key, where it is
// and the keys allowed there, never a silently defaulted field), every value present must have
// its type (`null` included), and only an absent key takes its documented default. The values
// are range-checked afterwards, with the other files. `config.json` and
// `dataset_statistics.json` belong to OpenVLA-OFT and are read leniently above.

/// `tacfilm.json` as written (the schema of `reference/model.md` §1).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct TacfilmJson {
    #[serde(default, deserialize_with = "text")]
    pub(super) fusion: Option<String>,
    #[serde(deserialize_with = "req_uint")]
    pub(super) num_actions_chunk: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) action_dim: usize,
    #[serde(default, deserialize_with = "uint")]
    pub(super) proprio_dim: Option<usize>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) num_images: Option<usize>,
    #[serde(default, deserialize_with = "text")]
    pub(super) normalization: Option<String>,
    #[serde(default, deserialize_with = "text")]
    pub(super) unnorm_key: Option<String>,
    #[serde(default, deserialize_with = "object")]
    pub(super) tactile_encoder: Option<TactileJson>,
    #[serde(default, deserialize_with = "objects")]
    pub(super) vision_towers: Option<Vec<TowerJson>>,
    #[serde(default, deserialize_with = "object")]
    pub(super) film: Option<FilmJson>,
    #[serde(default, deserialize_with = "object")]
    pub(super) concat: Option<ConcatJson>,
    #[serde(default, deserialize_with = "object")]
    pub(super) cross_attn: Option<CrossAttnJson>,
    /// Written by `tacfilm train`: the policy was trained with image augmentation.
    #[serde(default)]
    pub(super) image_aug: Option<bool>,
}

/// One entry of `vision_towers` (featurizer first, then fused_featurizer).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct TowerJson {
    #[serde(deserialize_with = "req_uint")]
    pub(super) embed_dim: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) depth: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) num_heads: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) mlp_hidden: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) patch_size: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) img_size: usize,
    #[serde(default, deserialize_with = "flag")]
    pub(super) class_token: Option<bool>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) reg_tokens: Option<usize>,
    #[serde(default, deserialize_with = "flag")]
    pub(super) layerscale: Option<bool>,
    #[serde(default, deserialize_with = "text")]
    pub(super) act: Option<String>,
    #[serde(default, deserialize_with = "nums")]
    pub(super) mean: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "nums")]
    pub(super) std: Option<Vec<f64>>,
}

/// `tactile_encoder`. `img_mean` / `img_std` are T3's input statistics.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct TactileJson {
    #[serde(default, deserialize_with = "text")]
    pub(super) kind: Option<String>,
    #[serde(deserialize_with = "req_uint")]
    pub(super) embed_dim: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) depth: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) num_heads: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) patch_size: usize,
    #[serde(deserialize_with = "req_uint")]
    pub(super) img_size: usize,
    #[serde(default, deserialize_with = "uint")]
    pub(super) in_chans: Option<usize>,
    #[serde(default, deserialize_with = "number")]
    pub(super) mlp_ratio: Option<f64>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) num_register_tokens: Option<usize>,
    #[serde(default, deserialize_with = "flag")]
    pub(super) layerscale: Option<bool>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) frame_stride: Option<usize>,
    #[serde(default, deserialize_with = "nums")]
    pub(super) img_mean: Option<Vec<f64>>,
    #[serde(default, deserialize_with = "nums")]
    pub(super) img_std: Option<Vec<f64>>,
    /// Sparsh only: which released checkpoint (`mae`, `ijepa`, `dino`); informational.
    #[serde(default, deserialize_with = "text")]
    pub(super) variant: Option<String>,
    /// T3 only: blocks of the shared trunk after the `depth` sensor-encoder blocks.
    #[serde(default, deserialize_with = "uint")]
    pub(super) trunk_depth: Option<usize>,
}

/// `film`. `blocks` is a preset name, one list for both towers, or a list per tower; it is
/// read as JSON and checked against the towers' depths.
#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct FilmJson {
    #[serde(default, deserialize_with = "text")]
    pub(super) placement: Option<String>,
    #[serde(default, deserialize_with = "json")]
    pub(super) blocks: Option<Value>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) hidden_dim: Option<usize>,
}

#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct ConcatJson {
    #[serde(default, deserialize_with = "text")]
    pub(super) tokens: Option<String>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) hidden_dim: Option<usize>,
}

#[derive(Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct CrossAttnJson {
    #[serde(default, deserialize_with = "uint")]
    pub(super) num_blocks: Option<usize>,
    #[serde(default, deserialize_with = "uint")]
    pub(super) num_heads: Option<usize>,
    #[serde(default, deserialize_with = "number")]
    pub(super) mlp_ratio: Option<f64>,
}

/// Reads and type-checks `tacfilm.json`; one line naming the file and the field on the first
/// unknown key, missing key or mistyped value.
pub(super) fn read_tacfilm(path: &Path) -> Result<TacfilmJson> {
    let v = read_json(path)?;
    ensure!(v.is_object(), "tacfilm.json is not a JSON object");
    serde_path_to_error::deserialize(v).map_err(|e| schema_error("tacfilm.json", &e))
}

/// `file: …` for a failed typed read, from the field path and serde's message: an unknown
/// key with the keys allowed where it is, a missing key, or `path = value is not …`.
pub(super) fn schema_error(
    file: &str,
    e: &serde_path_to_error::Error<serde_json::Error>,
) -> anyhow::Error {
    let path = e.path().to_string();
    // `.` is serde_path_to_error's name for the top level.
    let path = (path != ".").then_some(path);
    let msg = e.inner().to_string();
    if let Some((field, allowed)) = msg
        .strip_prefix("unknown field `")
        .and_then(|r| r.split_once("`, "))
    {
        // The path may end in the unknown key itself; the place is the section holding it.
        let section = path.as_deref().filter(|p| *p != field).map(|p| {
            p.strip_suffix(field)
                .and_then(|s| s.strip_suffix('.'))
                .unwrap_or(p)
        });
        let place = section.map_or("at the top level".to_string(), |p| format!("at {p}"));
        let allowed = allowed.replace('`', "");
        return anyhow!("{file}: unknown field {field:?} {place} ({allowed})");
    }
    if let Some(field) = msg
        .strip_prefix("missing field `")
        .and_then(|r| r.strip_suffix('`'))
    {
        let name = path.map_or(field.to_string(), |p| format!("{p}.{field}"));
        return anyhow!("{file}: `{name}` is missing");
    }
    match path {
        // The field deserializers below write `= value is not …`.
        Some(p) if msg.starts_with("= ") => anyhow!("{file}: {p} {msg}"),
        Some(p) => anyhow!("{file}: {p}: {msg}"),
        None => anyhow!("{file}: {msg}"),
    }
}

/// The error of a value of the wrong type, `= value is not what`; the path goes in front.
pub(super) fn not_a<E: de::Error>(what: &str, v: &Value) -> E {
    E::custom(format_args!("= {} is not {what}", show(v)))
}

/// A scalar field: read as JSON, then converted, or refused naming what it should have been.
pub(super) fn leaf<'de, D, T>(
    d: D,
    what: &str,
    f: impl FnOnce(&Value) -> Option<T>,
) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
{
    let v = Value::deserialize(d)?;
    f(&v).ok_or_else(|| not_a(what, &v))
}

pub(super) fn req_uint<'de, D: Deserializer<'de>>(d: D) -> Result<usize, D::Error> {
    leaf(d, "a non-negative integer", |v| {
        v.as_u64().and_then(|x| usize::try_from(x).ok())
    })
}

// The optional fields: `#[serde(default)]` gives `None` where the key is absent; a key that is
// present must hold its type, so `null` is refused rather than taken as absent.

pub(super) fn uint<'de, D: Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
    req_uint(d).map(Some)
}

pub(super) fn number<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
    Num::deserialize(d).map(|n| Some(n.0))
}

pub(super) fn flag<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
    leaf(d, "true or false", Value::as_bool).map(Some)
}

pub(super) fn text<'de, D: Deserializer<'de>>(d: D) -> Result<Option<String>, D::Error> {
    leaf(d, "a string", |v| v.as_str().map(String::from)).map(Some)
}

pub(super) fn json<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Value>, D::Error> {
    Value::deserialize(d).map(Some)
}

pub(super) fn nums<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Vec<f64>>, D::Error> {
    let v: Vec<Num> = d.deserialize_any(ListOf(PhantomData))?;
    Ok(Some(v.into_iter().map(|n| n.0).collect()))
}

pub(super) fn object<'de, D: Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<T>, D::Error> {
    d.deserialize_any(ObjectOf(PhantomData)).map(Some)
}

pub(super) fn objects<'de, D, T>(d: D) -> Result<Option<Vec<T>>, D::Error>
where
    D: Deserializer<'de>,
    T: Deserialize<'de>,
{
    let v: Vec<Section<T>> = d.deserialize_any(ListOf(PhantomData))?;
    Ok(Some(v.into_iter().map(|o| o.0).collect()))
}

/// A number, as an element of a list.
pub(super) struct Num(f64);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        leaf(d, "a number", Value::as_f64).map(Num)
    }
}

/// A section, as an element of a list.
pub(super) struct Section<T>(T);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Section<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        d.deserialize_any(ObjectOf(PhantomData)).map(Section)
    }
}

/// Refuses every JSON scalar for a field that must be `$what` (an object or an array).
macro_rules! refuse_scalars {
    ($what:expr) => {
        fn visit_bool<E: de::Error>(self, x: bool) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_i64<E: de::Error>(self, x: i64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_u64<E: de::Error>(self, x: u64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_f64<E: de::Error>(self, x: f64) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_str<E: de::Error>(self, x: &str) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::from(x)))
        }
        fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::Null))
        }
        fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
            Err(not_a($what, &Value::Null))
        }
    };
}

/// A JSON object read as the section `T` (never an array read field by field, which serde's
/// derive would otherwise accept).
pub(super) struct ObjectOf<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ObjectOf<T> {
    type Value = T;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an object")
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<T, A::Error> {
        T::deserialize(de::value::MapAccessDeserializer::new(map))
    }

    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<T, A::Error> {
        let v = Value::deserialize(de::value::SeqAccessDeserializer::new(seq))?;
        Err(not_a("an object", &v))
    }

    refuse_scalars!("an object");
}

/// A JSON array of `T`, each element's position in the path of its errors.
pub(super) struct ListOf<T>(PhantomData<T>);

impl<'de, T: Deserialize<'de>> Visitor<'de> for ListOf<T> {
    type Value = Vec<T>;

    fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str("an array")
    }

    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
        let mut out = Vec::new();
        while let Some(x) = seq.next_element()? {
            out.push(x);
        }
        Ok(out)
    }

    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Vec<T>, A::Error> {
        let v = Value::deserialize(de::value::MapAccessDeserializer::new(map))?;
        Err(not_a("an array", &v))
    }

    refuse_scalars!("an array");
}
