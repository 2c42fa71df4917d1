//! `dv_fuzz::bundle_archive` under libFuzzer.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    dv_fuzz::bundle_archive(data);
});
