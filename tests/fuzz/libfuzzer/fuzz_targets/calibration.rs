//! `dv_fuzz::calibration` under libFuzzer.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    dv_fuzz::calibration(data);
});
