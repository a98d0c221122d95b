//! Any text as a config file: an error, or a config whose every numeric key is within its
//! documented range; never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data)
        && let Ok(cfg) = rollscan::config::Config::parse(text, "fuzz.toml")
    {
        // Re-serialised and parsed again, it still validates (the ranges are not order- or
        // format-dependent).
        let again = toml::to_string(&cfg.file).unwrap();
        rollscan::config::Config::parse(&again, "again.toml").unwrap();
    }
});
