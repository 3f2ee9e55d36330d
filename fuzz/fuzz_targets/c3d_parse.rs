//! The C3D reader on arbitrary bytes: never panics.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = mocapfix::io::c3d::parse(data, &mocapfix::io::LoadOptions::default());
});
