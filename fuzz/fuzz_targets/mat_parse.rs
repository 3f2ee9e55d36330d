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
        let Ok(bytes) = fresh.to_bytes(Compression::LikeFile) else {
            // Only a v7.3 file may hold what a level 5 file cannot (dims beyond 2^31).
            assert_eq!(file.version, Version::V73, "a parsed level 5 file re-encodes");
            return;
        };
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
