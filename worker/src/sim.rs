//! A MuJoCo model and its simulation state, stepped by whole control periods.

use std::path::Path;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_data::MjtWarning;
use mujoco_rs::wrappers::mj_model::{MjtIntegrator, MjtObjBase, MjtTrn};

use crate::{Error, Result};

/// One simulation: an immutable model shared by `Arc` and the data stepped on it.
///
/// `Scene` is `Send`, so each simulation slot can own one on its own thread.
#[derive(Debug)]
pub struct Scene {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    /// Whether everything `mj_step1` computes (positions, contacts, inertia,
    /// constraints, velocities) is current for the present state, so that the next
    /// physics step can start at `mj_step2`. Set by [`Scene::forward`] and
    /// [`Scene::advance`]; cleared by anything that may change the state otherwise
    /// ([`Scene::data_mut`], [`Scene::step`], [`Scene::reset`]). Controls, which only
    /// `mj_step2` reads, go through [`Scene::ctrl_mut`] and keep it.
    primed: bool,
}

impl Scene {
    /// Loads a model from MJCF text; `origin` names it in errors.
    pub fn from_xml_str(origin: &str, xml: &str) -> Result<Scene> {
        let model = MjModel::from_xml_string(xml)
            .map_err(|err| Error::ModelLoad { origin: origin.to_owned(), message: err.to_string() })?;
        Ok(Scene::new(model))
    }

    /// Loads a model from an MJCF file (relative includes and meshes resolve next to it).
    pub fn from_file(path: &Path) -> Result<Scene> {
        Scene::from_file_edited(path, |_| {})
    }

    /// Loads a model from an MJCF file and lets `edit` change its numeric parameters
    /// before any data exists.
    pub fn from_file_edited(path: &Path, edit: impl FnOnce(&mut MjModel)) -> Result<Scene> {
        let mut model = MjModel::from_xml(path).map_err(|err| Error::ModelLoad {
            origin: path.display().to_string(),
            message: err.to_string(),
        })?;
        edit(&mut model);
        Ok(Scene::new(model))
    }

    fn new(model: MjModel) -> Scene {
        quiet_warnings();
        let model = Arc::new(model);
        Scene { data: MjData::new(Arc::clone(&model)), model, primed: false }
    }

    pub fn model(&self) -> &MjModel {
        &self.model
    }

    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        self.primed = false;
        &mut self.data
    }

    /// The data for a renderer, which reads the state (and uses the data's scratch
    /// stack) without changing it: the state stays primed for the next period.
    pub(crate) fn data_for_rendering(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }

    /// The names of the scene's cameras, in model order.
    pub fn camera_names(&self) -> Vec<String> {
        (0..self.model.ffi().ncam as usize)
            .filter_map(|id| self.model.id_to_name(MjtObjBase::mjOBJ_CAMERA, id).map(str::to_owned))
            .collect()
    }

    /// The actuators' controls. Writing them keeps the state primed: no part of
    /// `mj_step1` reads them.
    pub fn ctrl_mut(&mut self) -> &mut [f64] {
        self.data.ctrl_mut()
    }

    /// Simulated seconds since the last reset.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// The physics timestep of the model in seconds.
    pub fn timestep(&self) -> f64 {
        self.model().opt().timestep
    }

    /// Resets to keyframe `key` and recomputes derived quantities (positions, contacts).
    pub fn reset_to_keyframe(&mut self, key: usize) -> Result<()> {
        self.data.reset_keyframe(key).map_err(|err| Error::ModelLoad {
            origin: format!("keyframe {key}"),
            message: err.to_string(),
        })?;
        self.forward();
        Ok(())
    }

    /// For each actuator, the `qpos` address of the joint it drives, or `None` when
    /// its transmission is not a joint (tendon, site, ...).
    pub fn actuator_joint_qpos(&self) -> Vec<Option<usize>> {
        let qposadr = self.model.jnt_qposadr();
        self.model
            .actuator_trntype()
            .iter()
            .zip(self.model.actuator_trnid())
            .map(|(trn, id)| match trn {
                MjtTrn::mjTRN_JOINT => Some(qposadr[id[0] as usize] as usize),
                _ => None,
            })
            .collect()
    }

    /// Sets each joint actuator's control to its joint's current position, so that
    /// position-controlled joints hold the present pose. Keyframes hold no ctrl.
    pub fn hold_pose(&mut self) {
        for (i, adr) in self.actuator_joint_qpos().into_iter().enumerate() {
            if let Some(adr) = adr {
                let target = self.data.qpos()[adr];
                self.data.ctrl_mut()[i] = target;
            }
        }
    }

    /// Advances the physics by `n` timesteps with the current controls.
    pub fn step(&mut self, n: usize) {
        self.primed = false;
        for _ in 0..n {
            self.data.step();
        }
    }

    /// Like [`Scene::step`], but fails as soon as MuJoCo reports the simulation
    /// unstable (bad qacc, qpos or qvel: MuJoCo then resets the state by itself).
    pub fn step_checked(&mut self, n: usize) -> Result<(), Unstable> {
        self.primed = false;
        for _ in 0..n {
            self.data.step();
            self.check_stable()?;
        }
        Ok(())
    }

    /// One control period: `n` physics steps with the current controls, checked like
    /// [`Scene::step_checked`], that leave the reached state's positions and contacts
    /// current (what reward stages, observations and site Jacobians read), the same
    /// bits as `n` calls of `mj_step` followed by the position passes.
    ///
    /// `mj_step` is `mj_step1` (position and velocity passes: kinematics, inertia,
    /// collision, constraints) then `mj_step2` (actuation, the constraint solve, the
    /// integration), and only `mj_step2` reads the controls (MuJoCo's "step1, set
    /// controls, step2" loop). So the period ends with the `mj_step1` of the state
    /// reached, which is what readers need, and the next period starts at `mj_step2`:
    /// `n` steps' work in all, where a full recomputation after `n` `mj_step`s cost
    /// the ALOHA loop an eighth of its speed. (Euler and implicit integrators only:
    /// with RK4 `mj_step2` integrates by Euler, so those models take `mj_step`s and the
    /// position passes.)
    ///
    /// A state that MuJoCo's own `mj_checkPos`/`mj_checkVel` would reject is left
    /// as it is for the next period's first `mj_step` to reject (and reset), as
    /// `mj_step`s alone do (`mj_step1` would reset it now); only its positions are
    /// recomputed for the readers.
    pub fn advance(&mut self, n: usize) -> Result<(), Unstable> {
        if n == 0 {
            return Ok(());
        }
        let split = self.model.opt().integrator != MjtIntegrator::mjINT_RK4 as i32;
        // The state moves on from here: primed again only by the `mj_step1` below, so an
        // unstable step's early return leaves it unprimed.
        let primed = std::mem::take(&mut self.primed);
        if split && primed {
            self.data.step2();
        } else {
            self.data.step();
        }
        self.check_stable()?;
        self.step_checked(n - 1)?;
        if split && !self.state_is_bad() {
            self.data.step1();
            self.primed = true;
        } else {
            // The position passes alone: poses (`mj_kinematics`), the centres of mass
            // and motion axes of site Jacobians (`mj_comPos`), cameras (`mj_camlight`)
            // and contacts (`mj_collision`).
            self.data.kinematics();
            self.data.com_pos();
            self.data.camlight();
            self.data.collision();
        }
        Ok(())
    }

    /// What `mj_checkPos` and `mj_checkVel` test: a NaN, or a magnitude above
    /// MuJoCo's `mjMAXVAL`, in qpos or qvel.
    fn state_is_bad(&self) -> bool {
        const MJ_MAXVAL: f64 = 1e10;
        let bad = |x: &f64| x.is_nan() || x.abs() > MJ_MAXVAL;
        self.data.qpos().iter().any(bad) || self.data.qvel().iter().any(bad)
    }

    fn check_stable(&self) -> Result<(), Unstable> {
        let warnings = self.data.warning();
        for (kind, name) in UNSTABLE_WARNINGS {
            let stat = &warnings[kind as usize];
            if stat.number > 0 {
                return Err(Unstable { warning: name, time: self.data.time(), info: stat.lastinfo });
            }
        }
        Ok(())
    }

    /// Clears MuJoCo's warning counters and resets the data to the model defaults.
    pub fn reset(&mut self) {
        self.primed = false;
        self.data.reset();
    }

    /// Recomputes positions, contacts and everything derived from qpos and qvel.
    pub fn forward(&mut self) {
        self.data.forward();
        self.primed = true;
    }

    fn id(&self, kind: MjtObjBase, what: &'static str, name: &str) -> Result<usize> {
        self.model.name_to_id(kind, name).ok_or_else(|| Error::MissingElement { what, name: name.to_owned() })
    }

    pub fn geom_id(&self, name: &str) -> Result<usize> {
        self.id(MjtObjBase::mjOBJ_GEOM, "geom", name)
    }

    pub fn body_id(&self, name: &str) -> Result<usize> {
        self.id(MjtObjBase::mjOBJ_BODY, "body", name)
    }

    pub fn site_id(&self, name: &str) -> Result<usize> {
        self.id(MjtObjBase::mjOBJ_SITE, "site", name)
    }

    /// The `qpos` address of a named joint.
    pub fn joint_qpos(&self, name: &str) -> Result<usize> {
        let id = self.id(MjtObjBase::mjOBJ_JOINT, "joint", name)?;
        Ok(self.model.jnt_qposadr()[id] as usize)
    }

    /// The `qvel` address of a named joint.
    pub fn joint_qvel(&self, name: &str) -> Result<usize> {
        let id = self.id(MjtObjBase::mjOBJ_JOINT, "joint", name)?;
        Ok(self.model.jnt_dofadr()[id] as usize)
    }

    /// The geom pairs of the current contacts, in MuJoCo's order.
    pub fn contact_pairs(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        self.data.contact().iter().map(|c| (c.geom1 as usize, c.geom2 as usize))
    }
}

/// Replaces MuJoCo's default warning handler, which prints to stdout and appends to
/// `MUJOCO_LOG.TXT` in the working directory, with one that does nothing: every
/// warning is also counted in `mjData.warning`, which `step_checked` turns into the
/// episode's recorded end reason.
fn quiet_warnings() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    unsafe extern "C" fn ignore(_message: *const std::os::raw::c_char) {}
    ONCE.call_once(|| {
        // SAFETY: written once, before the first Scene exists (every Scene is made
        // through `Scene::new`, which waits for this), so no MuJoCo call reads the
        // handler while it changes.
        unsafe {
            mujoco_rs::mujoco_c::mju_user_warning = Some(ignore);
        }
    });
}

/// MuJoCo warnings that mean the simulation diverged.
const UNSTABLE_WARNINGS: [(MjtWarning, &str); 3] = [
    (MjtWarning::mjWARN_BADQACC, "bad qacc"),
    (MjtWarning::mjWARN_BADQPOS, "bad qpos"),
    (MjtWarning::mjWARN_BADQVEL, "bad qvel"),
];

/// The simulation went unstable: MuJoCo raised `warning` at simulated `time`.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("simulation unstable at t = {time:.3} s: MuJoCo warned {warning} (info {info})")]
pub struct Unstable {
    pub warning: &'static str,
    pub time: f64,
    pub info: i32,
}
