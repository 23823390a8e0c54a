//! Fuzzes `codec::decode::<Envelope>` (client -> daemon control messages); the invariants are
//! in `src/lib.rs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| poe_calib_fuzz::check_envelope(data));
