//! `decode` must never panic, whatever the bytes; anything it accepts must re-encode to the
//! an equal message and pass validation.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(msg) = kgrl_protocol::decode(data) {
        let again = kgrl_protocol::encode(&msg).expect("a decoded message is valid");
        assert_eq!(kgrl_protocol::decode(&again).expect("re-decodes"), msg);
    }
});
