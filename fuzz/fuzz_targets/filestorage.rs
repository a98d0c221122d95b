//! Any bytes as an OpenCV FileStorage calibration: parsing and reading a rig from it must return
//! an error or a calibration that validates, never panic or loop.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(tree) = rollscan::import::filestorage::parse(text)
        && let Ok(cal) = rollscan::import::calibration::rig_from_filestorage(&tree, "camera")
    {
        // Whatever was accepted round-trips through the writers.
        let back = rollscan::import::calibration::rig_to_filestorage(&cal);
        let y = rollscan::import::filestorage::to_yaml(&back);
        let x = rollscan::import::filestorage::to_xml(&back);
        assert!(rollscan::import::filestorage::parse(&y).is_ok(), "{y}");
        assert!(rollscan::import::filestorage::parse(&x).is_ok(), "{x}");
    }
});
