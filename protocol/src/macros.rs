//! Declarative macros for the wire's coded enums and bit sets.
//!
//! Defined first (lib.rs declares this module before the others) so every
//! layer can use them without importing a sibling.

/// Declares a `u8`-coded enum whose unassigned codes are kept in `Other`,
/// so decoding never fails on a value a newer peer introduced.
macro_rules! code_enum {
    ($(#[$meta:meta])* $name:ident { $($(#[$vmeta:meta])* $variant:ident = $code:literal,)* }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum $name {
            $($(#[$vmeta])* $variant,)*
            /// A code this version does not assign.
            Other(u8),
        }

        impl $name {
            pub const fn from_u8(code: u8) -> Self {
                match code {
                    $($code => $name::$variant,)*
                    other => $name::Other(other),
                }
            }

            pub const fn to_u8(self) -> u8 {
                match self {
                    $($name::$variant => $code,)*
                    $name::Other(other) => other,
                }
            }
        }
    };
}

/// Declares a bit-set newtype. Unknown bits are preserved but carry no
/// meaning; senders must set them to 0.
macro_rules! flag_set {
    ($(#[$meta:meta])* $name:ident : $ty:ty { $($(#[$fmeta:meta])* $flag:ident = $bit:expr,)* }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
        pub struct $name(pub $ty);

        impl $name {
            $($(#[$fmeta])* pub const $flag: $name = $name(1 << $bit);)*
            /// No bits set.
            pub const EMPTY: $name = $name(0);
            /// Every bit this version defines; the others are reserved.
            pub const DEFINED: $name = $name(0 $(| (1 << $bit))*);

            /// The bits set that this version reserves (must be 0 from a
            /// sender of this minor version or an older one).
            pub const fn reserved_bits(self) -> $ty {
                self.0 & !Self::DEFINED.0
            }

            pub const fn contains(self, other: $name) -> bool {
                self.0 & other.0 == other.0
            }

            pub const fn union(self, other: $name) -> $name {
                $name(self.0 | other.0)
            }
        }

        impl std::ops::BitOr for $name {
            type Output = $name;
            fn bitor(self, rhs: $name) -> $name {
                self.union(rhs)
            }
        }
    };
}

pub(crate) use {code_enum, flag_set};
