//! The gripper's opening against its servo angle: a table of measured (angle, opening) pairs, angles rising and
//! openings falling, interpolated linearly between them and held at the ends. Pure: no I/O. The config's table
//! (`[gripper] opening_mm_at_deg`) is the controller's calibration; the simulated gripper has its own as its truth.

/// The opening (mm between the fingers' inner faces) at gripper angle `deg`, by `table` (`[deg, mm]` pairs, angles
/// strictly rising, openings strictly falling, at least two): interpolated, and held at the table's ends.
pub fn opening_mm(table: &[[f64; 2]], deg: f64) -> f64 {
    interpolate(table, 0, 1, deg)
}

/// The gripper angle (deg) at which the fingers are `opening_mm` apart, by `table`: the inverse of [`opening_mm`]
/// within the table's range, held at its ends.
pub fn angle_deg(table: &[[f64; 2]], opening_mm: f64) -> f64 {
    interpolate(table, 1, 0, opening_mm)
}

/// Column `to` of `table` at `x` in column `from` (monotonic), linear between rows, held beyond the ends.
fn interpolate(table: &[[f64; 2]], from: usize, to: usize, x: f64) -> f64 {
    let rising = table.first().zip(table.last()).is_some_and(|(a, b)| a[from] <= b[from]);
    let key = |row: &[f64; 2]| if rising { row[from] } else { -row[from] };
    let k = if rising { x } else { -x };
    let Some(first) = table.first() else { return f64::NAN };
    if k <= key(first) || table.len() == 1 {
        return first[to];
    }
    for pair in table.windows(2) {
        let (a, b) = (&pair[0], &pair[1]);
        if k <= key(b) {
            let s = (k - key(a)) / (key(b) - key(a));
            return a[to] + s * (b[to] - a[to]);
        }
    }
    table[table.len() - 1][to]
}

/// Why `table` is not a usable gripper table, if it is not: fewer than two rows, a value not finite, angles not
/// strictly rising or openings not strictly falling, an opening below 0, or not covering `open_deg..=closed_deg`.
pub fn check(table: &[[f64; 2]], open_deg: f64, closed_deg: f64) -> Result<(), String> {
    if table.len() < 2 {
        return Err(format!("needs at least two [deg, mm] rows, got {}", table.len()));
    }
    if let Some(row) = table.iter().find(|r| !(r[0].is_finite() && r[1].is_finite()) || r[1] < 0.0) {
        return Err(format!("row {row:?}: the angle must be finite and the opening finite and 0 or more"));
    }
    if let Some(pair) = table.windows(2).find(|p| !(p[0][0] < p[1][0] && p[0][1] > p[1][1])) {
        return Err(format!(
            "rows {:?} then {:?}: the angles must rise and the openings fall (a larger angle closes the fingers)",
            pair[0], pair[1]
        ));
    }
    let (lo, hi) = (table[0][0], table[table.len() - 1][0]);
    if open_deg < lo || closed_deg > hi {
        return Err(format!(
            "covers {lo}..{hi} deg, not the gripper's whole travel open_deg..closed_deg ({open_deg}..{closed_deg} deg)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE: [[f64; 2]; 3] = [[-35.0, 40.0], [15.0, 20.0], [50.0, 6.0]];

    #[test]
    fn the_table_is_interpolated_both_ways_and_held_at_its_ends() {
        assert!((opening_mm(&TABLE, -10.0) - 30.0).abs() < 1e-9);
        assert!((opening_mm(&TABLE, 32.5) - 13.0).abs() < 1e-9);
        assert_eq!((opening_mm(&TABLE, -60.0), opening_mm(&TABLE, 80.0)), (40.0, 6.0));
        for deg in [-35.0, -20.0, 0.0, 15.0, 40.0, 50.0] {
            assert!((angle_deg(&TABLE, opening_mm(&TABLE, deg)) - deg).abs() < 1e-9, "{deg}");
        }
        assert_eq!((angle_deg(&TABLE, 50.0), angle_deg(&TABLE, 0.0)), (-35.0, 50.0));
    }

    #[test]
    fn a_table_that_is_not_monotonic_or_too_short_is_refused() {
        assert_eq!(check(&TABLE, -35.0, 50.0), Ok(()));
        assert!(check(&TABLE[..1], -35.0, 50.0).unwrap_err().contains("at least two"));
        let bumpy = [[-35.0, 40.0], [15.0, 41.0], [50.0, 6.0]];
        assert!(check(&bumpy, -35.0, 50.0).unwrap_err().contains("openings fall"));
        let back = [[-35.0, 40.0], [-40.0, 30.0]];
        assert!(check(&back, -35.0, 50.0).unwrap_err().contains("angles must rise"));
        assert!(check(&TABLE, -40.0, 50.0).unwrap_err().contains("whole travel"));
        assert!(check(&[[-35.0, 40.0], [50.0, -1.0]], -35.0, 50.0).is_err());
    }
}
