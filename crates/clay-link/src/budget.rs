//! The link budget: bytes per tick up and down for an array, and what each link carries.

use crate::frame::wire_len;
use crate::messages::{command_len, sensor_len};

/// A link a lab would use, with what it carries in practice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Link {
    /// Its name.
    pub name: &'static str,
    /// Usable payload bytes per second each way.
    pub bytes_per_s: f64,
    /// Where the figure comes from.
    pub basis: &'static str,
}

/// The links of the budget table.
pub const LINKS: &[Link] = &[
    Link {
        name: "UART 1 Mbaud",
        bytes_per_s: 100_000.0,
        basis: "8N1: 10 bits per byte",
    },
    Link {
        name: "USB full speed (CDC)",
        bytes_per_s: 1_000_000.0,
        basis: "12 Mbit/s; ~19 bulk packets of 64 B per 1 ms frame, ~1 MB/s in practice",
    },
    Link {
        name: "USB high speed (CDC)",
        bytes_per_s: 35_000_000.0,
        basis: "480 Mbit/s; ~35-40 MB/s bulk in practice",
    },
];

/// Bytes on the wire per tick for a `rows × cols` array: (device → host, host → device).
pub fn bytes_per_tick(rows: usize, cols: usize) -> (usize, usize) {
    (wire_len(sensor_len(rows * cols)), wire_len(command_len(rows, cols)))
}

/// The fraction of `link` that a `rows × cols` array at `rate_hz` ticks per second uses on its
/// busier direction (above 1: it does not fit; the array needs tiles or a faster link).
pub fn utilisation(rows: usize, cols: usize, rate_hz: f64, link: &Link) -> f64 {
    let (up, down) = bytes_per_tick(rows, cols);
    up.max(down) as f64 * rate_hz / link.bytes_per_s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_budget_is_the_layouts_arithmetic() {
        // 5×5: 14 header + 8 + 50 + 4 CRC = 76 bytes, +1 COBS, +2 delimiters.
        assert_eq!(bytes_per_tick(5, 5), (79, 37));
        let (up, _) = bytes_per_tick(100, 100);
        assert!(up > 20_000 && up < 20_200);
        assert!(utilisation(5, 5, 1000.0, &LINKS[0]) < 1.0);
        assert!(utilisation(30, 30, 1000.0, &LINKS[1]) > 1.0);
        assert!(utilisation(100, 100, 1000.0, &LINKS[2]) < 1.0);
    }
}
