//! The index spaces of the engine, one newtype each, so that an index of
//! one space cannot be used in another and "none" is `Option::None`, not a
//! sentinel value.
//!
//! * [`WeldedVertex`]: a vertex of the welded mesh (seam copies merged).
//! * [`SolveVertex`]: a welded vertex that takes part in the solve (its
//!   component holds a handle), centred and numbered densely.
//! * [`FreeUnknown`]: a solve vertex whose position is unknown (every solve
//!   vertex but the hard handles), a column of the factored matrix.
//! * [`HandleId`]: a handle of the session, in the order it was given.
//! * [`PointId`]: an input point of a frame (a feature or a landmark).
//!
//! Uploaded vertices stay `usize` at the API (they are what clients count
//! in); the service converts client integers to them checked.
//!
//! Each type holds `!i` in a `NonZeroU32`, so `Option<T>` is 4 bytes, as a
//! bare `u32` was. Indices are below `u32::MAX`: meshes index triangles with
//! `u32`, and the mesh limits (`engine::mesh::MeshLimits`) keep counts far lower.

use std::num::NonZeroU32;

macro_rules! index_type {
    ($(#[$meta:meta])* $name:ident) => {
        $(#[$meta])*
        #[derive(Clone, Copy, PartialEq, Eq, Hash)]
        pub struct $name(NonZeroU32);

        impl $name {
            /// The index `i` (below `u32::MAX`; larger values saturate to
            /// the largest index, which no mesh within the limits reaches).
            #[inline]
            pub fn new(i: usize) -> Self {
                let i = u32::try_from(i).unwrap_or(u32::MAX - 1).min(u32::MAX - 1);
                Self(NonZeroU32::new(!i).unwrap_or(NonZeroU32::MIN))
            }

            /// The index as a `usize`, for slicing.
            #[inline]
            pub fn get(self) -> usize {
                (!self.0.get()) as usize
            }

            /// The index as a `u32`.
            #[inline]
            pub fn raw(self) -> u32 {
                !self.0.get()
            }
        }

        // ordered by the index (the stored `!i` runs the other way)
        impl Ord for $name {
            fn cmp(&self, other: &Self) -> std::cmp::Ordering {
                self.raw().cmp(&other.raw())
            }
        }

        impl PartialOrd for $name {
            fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(other))
            }
        }

        impl std::fmt::Debug for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "{}({})", stringify!($name), self.get())
            }
        }
    };
}

index_type!(
    /// A vertex of the welded mesh (`engine::mesh::weld::Weld`).
    WeldedVertex
);
index_type!(
    /// A vertex of the solve mesh (a welded vertex whose component holds a
    /// handle).
    SolveVertex
);
index_type!(
    /// An unknown of the factored system: a solve vertex that is not a hard
    /// handle.
    FreeUnknown
);
index_type!(
    /// A handle of a deformation session, in the order given.
    HandleId
);
index_type!(
    /// An input point of a frame: a feature or a landmark, in the order the
    /// client sends them.
    PointId
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_index_round_trips_and_its_option_is_four_bytes() {
        for i in [0usize, 1, 41, 1 << 20, u32::MAX as usize - 1] {
            assert_eq!(SolveVertex::new(i).get(), i);
            assert_eq!(HandleId::new(i).raw() as usize, i);
        }
        assert_eq!(std::mem::size_of::<Option<FreeUnknown>>(), 4);
        assert!(SolveVertex::new(3) < SolveVertex::new(4));
        let mut v = [HandleId::new(9), HandleId::new(2), HandleId::new(5)];
        v.sort();
        assert_eq!(v.binary_search(&HandleId::new(5)), Ok(1));
        assert_eq!(format!("{:?}", PointId::new(7)), "PointId(7)");
    }
}
