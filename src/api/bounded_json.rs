//! Deserializers that keep what a JSON request makes the server hold proportional to its numbers, not to
//! the structure around them: short lists stay short, parameters stay scalars, tensor data goes straight
//! into floats.

use std::fmt;

use serde::Deserializer;
use serde::de::{Deserialize, DeserializeSeed, Error as _, MapAccess, SeqAccess, Visitor};
use serde_json::{Map, Number, Value};

use crate::pipeline::Orient;

/// Inputs, outputs and shape dimensions: a request needs a handful; more are refused while reading.
pub const MAX_LIST: usize = 16;
/// Request, input and output parameters.
pub const MAX_PARAMETERS: usize = 64;

/// A list of at most [`MAX_LIST`] items.
pub fn list<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Vec<T>, D::Error> {
    struct Bounded<T>(std::marker::PhantomData<T>);
    impl<'de, T: Deserialize<'de>> Visitor<'de> for Bounded<T> {
        type Value = Vec<T>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "a list of at most {MAX_LIST} items")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Vec<T>, A::Error> {
            let mut out = Vec::new();
            while let Some(item) = seq.next_element()? {
                if out.len() == MAX_LIST {
                    return Err(A::Error::custom(format!("more than {MAX_LIST} items in a list")));
                }
                out.push(item);
            }
            Ok(out)
        }
    }
    d.deserialize_seq(Bounded(std::marker::PhantomData))
}

/// An optional list of at most [`MAX_LIST`] items (`null` or absent: none).
pub fn optional_list<'de, D: Deserializer<'de>, T: Deserialize<'de>>(d: D) -> Result<Option<Vec<T>>, D::Error> {
    Ok(Option::<Listed<T>>::deserialize(d)?.map(|l| l.0))
}

/// A list of at most [`MAX_LIST`] items, as a type.
struct Listed<T>(Vec<T>);

impl<'de, T: Deserialize<'de>> Deserialize<'de> for Listed<T> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        list(d).map(Listed)
    }
}

/// A parameters object: at most [`MAX_PARAMETERS`] entries, each a boolean, number or string (what the
/// protocol allows; a nested value is refused before it is read).
pub fn parameters<'de, D: Deserializer<'de>>(d: D) -> Result<Map<String, Value>, D::Error> {
    struct Parameters;
    impl<'de> Visitor<'de> for Parameters {
        type Value = Map<String, Value>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            write!(f, "an object of at most {MAX_PARAMETERS} boolean, number or string parameters")
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut out = Map::new();
            while let Some(key) = map.next_key::<String>()? {
                if out.len() == MAX_PARAMETERS {
                    return Err(A::Error::custom(format!("more than {MAX_PARAMETERS} parameters")));
                }
                let value = map.next_value::<Scalar>()?.0;
                out.insert(key, value);
            }
            Ok(out)
        }
    }
    d.deserialize_map(Parameters)
}

/// `orient` of a `/v1` JSON body: `"none"`, `"consistent"`, `"viewpoint:x,y,z"` or `{"viewpoint": [x, y, z]}`,
/// read as it arrives (an untagged serde enum would first copy the whole value, whatever its size, into a
/// tree of about 40 heap bytes per one-digit number).
pub fn orient<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Orient>, D::Error> {
    const EXPECTED: &str = "`orient` must be \"none\", \"consistent\" or {\"viewpoint\": [x, y, z]}";
    struct OrientVisitor;
    impl<'de> Visitor<'de> for OrientVisitor {
        type Value = Option<Orient>;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str(EXPECTED)
        }
        fn visit_none<E>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_unit<E>(self) -> Result<Self::Value, E> {
            Ok(None)
        }
        fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
            d.deserialize_any(self)
        }
        fn visit_str<E: serde::de::Error>(self, name: &str) -> Result<Self::Value, E> {
            match name {
                "none" => Ok(Some(Orient::None)),
                "consistent" => Ok(Some(Orient::Consistent)),
                v if v == "viewpoint" || v.starts_with("viewpoint:") => Orient::parse(v).map(Some).map_err(E::custom),
                other => Err(E::custom(format!(
                    "unknown orient `{}`: expected none, consistent or {{\"viewpoint\": [x, y, z]}}",
                    crate::error::clip(other)
                ))),
            }
        }
        fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
            let mut viewpoint = None;
            while let Some(key) = map.next_key::<std::borrow::Cow<'_, str>>()? {
                if key != "viewpoint" || viewpoint.is_some() {
                    return Err(A::Error::custom(EXPECTED));
                }
                viewpoint = Some(map.next_value::<Listed<f32>>()?.0);
            }
            let coords = viewpoint.ok_or_else(|| A::Error::custom(EXPECTED))?;
            Orient::viewpoint(&coords).map(Some).map_err(A::Error::custom)
        }
    }
    d.deserialize_option(OrientVisitor)
}

/// One parameter value.
struct Scalar(Value);

impl<'de> Deserialize<'de> for Scalar {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct ScalarVisitor;
        impl Visitor<'_> for ScalarVisitor {
            type Value = Scalar;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a boolean, number or string parameter")
            }
            fn visit_bool<E>(self, v: bool) -> Result<Scalar, E> {
                Ok(Scalar(Value::Bool(v)))
            }
            fn visit_i64<E>(self, v: i64) -> Result<Scalar, E> {
                Ok(Scalar(Value::Number(v.into())))
            }
            fn visit_u64<E>(self, v: u64) -> Result<Scalar, E> {
                Ok(Scalar(Value::Number(v.into())))
            }
            fn visit_f64<E>(self, v: f64) -> Result<Scalar, E> {
                Ok(Scalar(Number::from_f64(v).map_or(Value::Null, Value::Number)))
            }
            fn visit_str<E>(self, v: &str) -> Result<Scalar, E> {
                Ok(Scalar(Value::String(v.to_string())))
            }
            fn visit_string<E>(self, v: String) -> Result<Scalar, E> {
                Ok(Scalar(Value::String(v)))
            }
        }
        d.deserialize_any(ScalarVisitor)
    }
}

/// The numbers of a tensor's `data`, flat or nested (row-major), as f32 (out-of-range values become ±inf,
/// which the pipeline refuses as non-finite). serde_json's nesting limit bounds the recursion.
pub struct FlatNumbers(pub Vec<f32>);

impl<'de> Deserialize<'de> for FlatNumbers {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let mut out = Vec::new();
        Flatten(&mut out).deserialize(d)?;
        Ok(FlatNumbers(out))
    }
}

struct Flatten<'a>(&'a mut Vec<f32>);

impl<'de> DeserializeSeed<'de> for Flatten<'_> {
    type Value = ();
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Flatten<'_> {
    type Value = ();
    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str("tensor data: numbers, or lists of them")
    }
    fn visit_i64<E>(self, v: i64) -> Result<(), E> {
        self.0.push(v as f32);
        Ok(())
    }
    fn visit_u64<E>(self, v: u64) -> Result<(), E> {
        self.0.push(v as f32);
        Ok(())
    }
    fn visit_f64<E>(self, v: f64) -> Result<(), E> {
        self.0.push(v as f32);
        Ok(())
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
        while seq.next_element_seed(Flatten(&mut *self.0))?.is_some() {}
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    struct Doc {
        #[serde(default, deserialize_with = "list")]
        items: Vec<u8>,
        #[serde(default, deserialize_with = "optional_list")]
        maybe: Option<Vec<u8>>,
        #[serde(default, deserialize_with = "parameters")]
        parameters: Map<String, Value>,
        #[serde(default)]
        data: Option<FlatNumbers>,
    }

    fn parse(text: &str) -> Result<Doc, serde_json::Error> {
        serde_json::from_str(text)
    }

    #[test]
    fn lists_stop_at_their_bound() {
        assert_eq!(parse(&format!("{{\"items\": {:?}}}", vec![1; MAX_LIST])).unwrap().items.len(), MAX_LIST);
        let e = parse(&format!("{{\"items\": {:?}}}", vec![1; MAX_LIST + 1])).err().unwrap();
        assert!(e.to_string().contains("more than 16 items"), "{e}");
        assert_eq!(parse(r#"{"maybe": null}"#).unwrap().maybe, None);
        assert_eq!(parse(r#"{"maybe": [1]}"#).unwrap().maybe, Some(vec![1]));
        assert!(parse(&format!("{{\"maybe\": {:?}}}", vec![1; MAX_LIST + 1])).is_err());
    }

    #[test]
    fn parameters_are_few_scalars() {
        let p = parse(r#"{"parameters": {"a": true, "b": 3, "c": -1.5, "d": "x"}}"#).unwrap().parameters;
        assert_eq!(p["a"], Value::Bool(true));
        assert_eq!(p["d"], Value::String("x".into()));
        assert!(parse(r#"{"parameters": {"a": [1, 2]}}"#).is_err(), "a list is not a parameter");
        assert!(parse(r#"{"parameters": {"a": {"b": 1}}}"#).is_err(), "nor an object");
        let many: Vec<String> = (0..=MAX_PARAMETERS).map(|i| format!("\"k{i}\": 1")).collect();
        assert!(parse(&format!("{{\"parameters\": {{{}}}}}", many.join(","))).is_err());
    }

    #[derive(serde::Deserialize)]
    struct WithOrient {
        #[serde(default, deserialize_with = "orient")]
        orient: Option<Orient>,
    }

    #[test]
    fn orient_forms_and_refusals() {
        let read = |text: &str| serde_json::from_str::<WithOrient>(text).map(|w| w.orient);
        assert_eq!(read("{}").unwrap(), None);
        assert_eq!(read(r#"{"orient": null}"#).unwrap(), None);
        assert_eq!(read(r#"{"orient": "none"}"#).unwrap(), Some(Orient::None));
        assert_eq!(read(r#"{"orient": "consistent"}"#).unwrap(), Some(Orient::Consistent));
        assert_eq!(read(r#"{"orient": "viewpoint:1,2,3"}"#).unwrap(), Some(Orient::Viewpoint([1.0, 2.0, 3.0])));
        assert_eq!(read(r#"{"orient": {"viewpoint": [1, 2, 3]}}"#).unwrap(), Some(Orient::Viewpoint([1.0, 2.0, 3.0])));
        let message = |text: &str| read(text).unwrap_err().to_string();
        assert!(message(r#"{"orient": {"viewpoint": [1, 2]}}"#).contains("three"));
        assert!(message(r#"{"orient": "outward-ish"}"#).contains("unknown orient"));
        assert!(message(r#"{"orient": {"other": 1}}"#).contains("must be"));
        assert!(message(r#"{"orient": [1, 2, 3]}"#).contains("must be"));
        let long = format!(r#"{{"orient": {{"viewpoint": {:?}}}}}"#, vec![0; MAX_LIST + 1]);
        assert!(message(&long).contains("more than 16 items"));
    }

    #[test]
    fn tensor_data_flattens_nested_lists_and_refuses_anything_else() {
        let d = parse(r#"{"data": [[1, 2, 3], [4.5, -1, 1e300]]}"#).unwrap().data.unwrap().0;
        assert_eq!(&d[..5], &[1.0, 2.0, 3.0, 4.5, -1.0]);
        assert!(d[5].is_infinite());
        assert_eq!(parse(r#"{"data": 7}"#).unwrap().data.unwrap().0, vec![7.0]);
        for bad in [r#"{"data": ["1"]}"#, r#"{"data": [null]}"#, r#"{"data": [{"x": 1}]}"#, r#"{"data": [true]}"#] {
            assert!(parse(bad).is_err(), "{bad}");
        }
    }
}
