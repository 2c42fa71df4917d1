//! `dv_fuzz::image` under libFuzzer.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    dv_fuzz::image(data);
});
