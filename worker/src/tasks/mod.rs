//! The tasks behind [`crate::task::Task`]: the built-in `peg-slot` and the two ALOHA
//! bimanual tasks, and [`make_task`], which builds one by name.

pub mod aloha;
pub mod peg_slot;

use crate::native::AssetsDir;
use crate::task::Task;
use crate::{Error, Result};

/// The names [`make_task`] accepts, the built-in default first: the core's one list,
/// which specs are validated against (a test checks that each task module's name is in
/// it).
pub const TASK_NAMES: [&str; 3] = flywheel_core::spec::TASKS;

/// Builds a task by name. The ALOHA tasks load their scene from the assets directory.
pub fn make_task(name: &str, assets: Option<&AssetsDir>) -> Result<Box<dyn Task>> {
    match name {
        peg_slot::NAME => Ok(Box::new(peg_slot::PegSlot::new()?)),
        aloha::INSERTION | aloha::TRANSFER_CUBE => {
            Ok(Box::new(aloha::Aloha::new(name, &AssetsDir::given_or_resolved(assets)?)?))
        }
        _ => Err(Error::UnknownTask { name: name.to_owned() }),
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// Each task module names itself with an entry of the one list, in its order, and
    /// an unknown name is refused with the list.
    #[test]
    fn the_task_modules_are_the_listed_tasks() {
        assert_eq!([peg_slot::NAME, aloha::INSERTION, aloha::TRANSFER_CUBE], TASK_NAMES);
        let Err(err) = make_task("peg", None) else { panic!("an unknown task") };
        assert_eq!(
            err.to_string(),
            "unknown task \"peg\" (expected one of peg-slot, aloha-insertion, aloha-transfer-cube)"
        );
    }
}
