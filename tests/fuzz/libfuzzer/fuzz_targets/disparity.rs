//! `dv_fuzz::disparity` under libFuzzer.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    dv_fuzz::disparity(data);
});
