//! The MAT reader on arbitrary bytes: never panics, and whatever parses re-encodes into a
//! file that parses to the same arrays (by value: a v7.3 file is re-encoded as v7).
#![no_main]

use libfuzzer_sys::fuzz_target;
use mocapfix::io::mat::{Compression, MatFile, Version};

fuzz_target!(|data: &[u8]| {
    if let Ok(file) = MatFile::parse(data) {
        if file.version == Version::V4 {
            return;
        }
        let mut fresh = file.clone();
        fresh.mark_all_changed();
        let bytes = fresh.to_bytes(Compression::LikeFile).expect("a parsed file re-encodes");
        let back = MatFile::parse(&bytes).expect("a re-encoded file parses");
        assert_eq!(back.vars.len(), file.vars.len());
        for (a, b) in file.vars.iter().zip(&back.vars) {
            assert!(a.array.same_value(&b.array), "variable {} changed", a.name());
            if file.version != Version::V73 {
                assert_eq!(a.array, b.array);
            }
        }
    }
});
