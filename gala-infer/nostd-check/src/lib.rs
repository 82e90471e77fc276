//! Links gala-infer into a `#![no_std]` static library with its own panic handler.
#![no_std]

use gala_infer::gala_formats::Model;
use gala_infer::{Features, Head, Mode, Outputs, Simd};

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {}
}

/// Decodes a model, prepares the head in fixed stack buffers and evaluates one feature
/// vector; returns its code id, or a negative number on error (-1 decode, -2 too big,
/// -3 evaluation).
///
/// # Safety
/// `bytes` must point to `len` readable bytes.
#[no_mangle]
pub unsafe extern "C" fn gala_nostd_check(
    bytes: *const u8,
    len: usize,
    feature: *const f32,
) -> i32 {
    let bytes = unsafe { core::slice::from_raw_parts(bytes, len) };
    let Ok(model) = Model::decode(bytes) else {
        return -1;
    };
    let sizes = Head::sizes(&model);
    let mut ws = [0f32; 8192];
    let mut scratch = [0f32; 8192];
    if sizes.workspace > ws.len() || sizes.scratch > scratch.len() || model.d_ins > 64 {
        return -2;
    }
    let Ok(head) = Head::new(&model, &mut ws, &mut scratch, Simd::detect()) else {
        return -3;
    };
    let d = head.d_ins();
    let x = unsafe { core::slice::from_raw_parts(feature, d) };
    let mut code = [0u16; 1];
    let out = Outputs {
        lang: None,
        probs: None,
        codes: Some(&mut code),
    };
    match head.eval(Mode::Codebook, Features::F32(x), &mut scratch, out) {
        Ok(()) => code[0] as i32,
        Err(_) => -3,
    }
}
