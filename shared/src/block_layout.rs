//! The blocks' memory layout as this build has it — each block's iceoryx2 type name, size,
//! alignment and every field's offset, size and type — for peers written in other languages:
//! `rodloop blocks` prints it, and the Python mirror (`drivers/python/rodloop_blocks.py`) is
//! tested against it (`tests/e2e/python_driver.rs`). Nothing here is written by hand but the
//! field lists, and those the compiler holds to the structs: a field added to a block and not
//! listed here is a compile error.

use crate::blocks::{Command, Estimate, Header, Imu, Measurement, Truth};
use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;

/// One field of a block.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct Field {
    pub name: &'static str,
    /// Bytes from the start of the block.
    pub offset: usize,
    pub size: usize,
    /// The field's Rust type as `std::any::type_name` spells it: `u64`, `[[f64; 161]; 3]`,
    /// `rodloop_shared::blocks::Header`.
    #[serde(rename = "type")]
    pub type_: &'static str,
}

/// One block: what an iceoryx2 peer in any language must declare to open its service.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct BlockLayout {
    pub name: &'static str,
    /// The iceoryx2 payload type name (`#[type_name(..)]`): a peer's must be the same.
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

/// The size and type of the field that `get` reads, without a block to read it from.
fn field_of<B, F>(_get: fn(&B) -> &F) -> (usize, &'static str) {
    (size_of::<F>(), std::any::type_name::<F>())
}

macro_rules! layout {
    ($t:ident { $($field:ident),+ }) => {{
        // never called: it compiles only while the list names every field of the block
        #[allow(dead_code)]
        fn every_field_is_listed(b: &$t) {
            let $t { $($field: _),+ } = b;
        }
        BlockLayout {
            name: stringify!($t),
            // SAFETY: `type_name` only returns the name given in `#[type_name(..)]`; the
            // caller's duty it documents (an identical layout on every peer) is what the
            // layout printed here lets other languages' peers check.
            type_name: unsafe { <$t as ZeroCopySend>::type_name() },
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$({
                let (size, type_) = field_of(|b: &$t| &b.$field);
                Field {
                    name: stringify!($field),
                    offset: std::mem::offset_of!($t, $field),
                    size,
                    type_,
                }
            }),+],
        }
    }};
}

/// Every block of the contract, the header first, in the order `blocks.rs` declares them.
pub fn layouts() -> Vec<BlockLayout> {
    vec![
        layout!(Header {
            tick,
            capture,
            time,
            nodes,
            version,
            layout,
            ds
        }),
        layout!(Measurement { header, s, y }),
        layout!(Imu { header, s, w, f }),
        layout!(Truth { header, p, r, v, w }),
        layout!(Estimate {
            header,
            p,
            r,
            v,
            w,
            q,
            u,
            material,
            p_cov,
            r_cov
        }),
        layout!(Command {
            header,
            f,
            l,
            f_rate,
            l_rate
        }),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::blocks::VERSION;

    #[test]
    fn the_fields_tile_each_block_in_order() {
        for b in layouts() {
            let mut end = 0;
            for f in &b.fields {
                assert!(f.offset >= end, "{}.{} overlaps", b.name, f.name);
                end = f.offset + f.size;
            }
            assert_eq!(end, b.size, "{}: no padding at the end", b.name);
        }
    }

    #[test]
    fn the_type_names_carry_the_version() {
        for b in layouts() {
            assert_eq!(
                b.type_name,
                format!("rodloop::{}::v{VERSION}", b.name),
                "{}",
                b.name
            );
        }
    }
}
