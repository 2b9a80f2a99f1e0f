//! The tasks behind [`crate::task::Task`]: the built-in `peg-slot` and the two ALOHA
//! bimanual tasks.

pub mod aloha;
pub mod peg_slot;

/// Which of a fixed set of geoms touch one geom, from the current contact list.
pub(crate) fn touching(
    pairs: impl Iterator<Item = (usize, usize)>,
    geom: usize,
    others: &[usize],
) -> Vec<bool> {
    let mut touched = vec![false; others.len()];
    for (a, b) in pairs {
        let other = if a == geom {
            b
        } else if b == geom {
            a
        } else {
            continue;
        };
        if let Some(i) = others.iter().position(|&g| g == other) {
            touched[i] = true;
        }
    }
    touched
}
