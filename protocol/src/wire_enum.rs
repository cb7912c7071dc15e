//! `wire_enum!`: enums on the wire that keep unknown values.
//!
//! Every enum that crosses a wire as a number is declared with this macro (the smoltcp habit):
//! a value this version does not know decodes to `Unknown(raw)` instead of failing, and encodes
//! back to the same raw number. `Unknown` must only hold unassigned values: `Unknown(known)` is
//! normalised to the named variant when it is decoded again.
//!
//! The generated type converts both ways with `From`, and implements serde as the bare integer
//! (postcard: `u8` is one raw byte, `u16`/`u32` are varints).
//!
//! Panic contract: the generated code never panics.

/// Declares a `Copy` enum with a fixed integer representation and an `Unknown(raw)` variant.
macro_rules! wire_enum {
    (
        $(#[$attr:meta])*
        pub enum $name:ident($repr:ty) {
            $( $(#[$vattr:meta])* $variant:ident = $value:expr, )+
        }
    ) => {
        $(#[$attr])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $( $(#[$vattr])* $variant, )+
            /// A value this version of the protocol does not know, kept as received.
            Unknown($repr),
        }

        impl From<$repr> for $name {
            fn from(raw: $repr) -> Self {
                match raw {
                    $( $value => Self::$variant, )+
                    other => Self::Unknown(other),
                }
            }
        }

        impl From<$name> for $repr {
            fn from(value: $name) -> Self {
                match value {
                    $( $name::$variant => $value, )+
                    $name::Unknown(other) => other,
                }
            }
        }

        impl $name {
            /// Every named (known) variant, in declaration order.
            pub const KNOWN: &'static [$name] = &[ $( $name::$variant, )+ ];

            /// The raw number carried on the wire.
            pub fn raw(self) -> $repr {
                <$repr>::from(self)
            }

            /// `true` for `Unknown(_)`.
            pub fn is_unknown(self) -> bool {
                matches!(self, Self::Unknown(_))
            }
        }

        impl serde::Serialize for $name {
            fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
                <$repr as serde::Serialize>::serialize(&<$repr>::from(*self), serializer)
            }
        }

        impl<'de> serde::Deserialize<'de> for $name {
            fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
                <$repr as serde::Deserialize<'de>>::deserialize(deserializer).map(Self::from)
            }
        }
    };
}

pub(crate) use wire_enum;
