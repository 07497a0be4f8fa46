//! The font the plots draw their text with, compiled into the binary.
//!
//! plotters' `ttf` feature finds fonts through the system's fontconfig and FreeType, which a
//! manylinux wheel may not link and a minimal machine may not have. Its `ab_glyph` feature draws
//! from fonts registered at run time instead, so the runner and the examples register one
//! subset of DejaVu Sans (`assets/DejaVuSans-subset.ttf`, licence in `assets/FONT-LICENSE`)
//! under the family name they ask for.

use std::sync::Once;

/// The family name the plots use in their text styles, e.g. `(plot_font::FAMILY, 22)`.
pub const FAMILY: &str = "sans-serif";

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans-subset.ttf");

/// Registers the bundled font under [`FAMILY`] for every style (bold and italic fall back to
/// it). Idempotent and cheap after the first call; call it before drawing any text.
pub fn register() {
    static REGISTERED: Once = Once::new();
    REGISTERED.call_once(|| {
        if plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, FONT).is_err() {
            // The bytes are compiled in and tested, so this is a broken build, not bad input.
            panic!("the bundled plot font (assets/DejaVuSans-subset.ttf) does not parse");
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use plotters::prelude::*;

    fn dark_pixels(draw_text: bool) -> usize {
        let (w, h) = (200u32, 60u32);
        let mut buf = vec![255u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            if draw_text {
                register();
                root.draw_text("return ±95%", &(FAMILY, 24).into_font().color(&BLACK), (5, 15))
                    .expect("drawing text with the bundled font");
            }
            root.present().unwrap();
        }
        buf.chunks(3).filter(|p| p.iter().all(|&c| c < 128)).count()
    }

    #[test]
    fn bundled_font_draws_text() {
        assert_eq!(dark_pixels(false), 0);
        // A 24-px line of eleven glyphs inks a few hundred pixels; an empty or unparsed font none.
        let inked = dark_pixels(true);
        assert!(inked > 150, "only {inked} dark pixels: the text did not render");
    }

    #[test]
    fn register_twice_is_harmless() {
        register();
        register();
        let style = (FAMILY, 12).into_font();
        let (w, h) = style.box_size("Hopper-v5").expect("measuring text");
        assert!(w > 20 && h > 5, "box {w}x{h}");
    }
}
