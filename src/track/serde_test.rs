//! A minimal self-describing deserializer for tests: a map of numbers and
//! strings, enough to drive derived `Deserialize` impls the way TOML's
//! `{ kind = "dip", chainage_m = 1500.0 }` does, without a format crate.

use serde::de::value::{Error as DeError, MapDeserializer};
use serde::de::{Deserialize, Deserializer, IntoDeserializer, Visitor};

/// A scenario-file value.
#[derive(Clone)]
pub(crate) enum V {
    /// A float.
    N(f64),
    /// An integer.
    U(u64),
    /// A string.
    S(&'static str),
}

impl<'de> Deserializer<'de> for V {
    type Error = DeError;
    fn deserialize_any<W: Visitor<'de>>(self, v: W) -> Result<W::Value, DeError> {
        match self {
            V::N(x) => v.visit_f64(x),
            V::U(x) => v.visit_u64(x),
            V::S(s) => v.visit_borrowed_str(s),
        }
    }
    /// A string names a unit variant, as in TOML and JSON.
    fn deserialize_enum<W: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        v: W,
    ) -> Result<W::Value, DeError> {
        match self {
            V::S(s) => v.visit_enum(s.into_deserializer()),
            other => other.deserialize_any(v),
        }
    }
    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf option unit unit_struct newtype_struct seq tuple
        tuple_struct map struct identifier ignored_any
    }
}

impl<'de> IntoDeserializer<'de, DeError> for V {
    type Deserializer = V;
    fn into_deserializer(self) -> V {
        self
    }
}

/// Deserialises `T` from a flat table of entries.
pub(crate) fn parse<T: for<'de> Deserialize<'de>>(entries: &[(&'static str, V)]) -> Result<T, DeError> {
    T::deserialize(MapDeserializer::new(entries.iter().cloned()))
}
