//! Real MuJoCo: models from MJCF text and from the gym-aloha assets, stepped and
//! checked against physics computed by hand.

use worker::sim::Scene;

use crate::support::{assert_close, assets};

const FALLING_BALL: &str = r#"
<mujoco>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="ball" pos="0 0 10">
      <freejoint/>
      <geom type="sphere" size="0.1" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"#;

/// A body dropped from rest falls g*t^2/2: exactly g*dt^2*n*(n+1)/2 after n steps of
/// MuJoCo's semi-implicit Euler integrator, which is within 0.2% of the continuous
/// g*t^2/2 at t = 0.5 s.
#[test]
fn dropped_body_falls_by_half_g_t_squared() {
    let mut scene = Scene::from_xml_str("falling ball", FALLING_BALL).unwrap();
    let z0 = scene.data().qpos()[2];
    let n = 500;
    scene.step(n);
    let (g, dt) = (9.81, 0.001);
    let drop = z0 - scene.data().qpos()[2];
    assert_close("time", scene.time(), 0.5, 1e-12);
    let n = n as f64;
    assert_close("drop vs semi-implicit Euler", drop, g * dt * dt * n * (n + 1.0) / 2.0, 1e-9);
    let t: f64 = 0.5;
    assert_close("drop vs g t^2 / 2", drop, g * t * t / 2.0, 0.002 * g * t * t / 2.0);
    // Nothing pushes it sideways.
    assert_close("x", scene.data().qpos()[0], 0.0, 1e-12);
    assert_close("y", scene.data().qpos()[1], 0.0, 1e-12);
}

const LIMITED_PENDULUM: &str = r#"
<mujoco>
  <option timestep="0.001"/>
  <worldbody>
    <body name="arm">
      <joint name="hinge" type="hinge" axis="0 1 0" limited="true" range="0 45" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.02" mass="1"/>
    </body>
  </worldbody>
</mujoco>
"#;

/// A horizontal rod on a hinge limited to [0, 45] degrees swings down under gravity
/// (towards positive angles about +y) and comes to rest on its 45 degree stop without
/// passing it by more than MuJoCo's soft-constraint slack.
#[test]
fn hinge_stops_at_its_joint_limit() {
    let mut scene = Scene::from_xml_str("limited pendulum", LIMITED_PENDULUM).unwrap();
    let limit = 45f64.to_radians();
    assert_close("range from degrees", scene.model().jnt_range()[0][1], limit, 1e-12);
    let mut max_q = f64::MIN;
    for _ in 0..2000 {
        scene.step(1);
        max_q = max_q.max(scene.data().qpos()[0]);
    }
    assert!(max_q < limit + 0.05, "overshot the limit: {max_q} > {limit}");
    assert_close("rest angle", scene.data().qpos()[0], limit, 0.01);
    assert_close("rest velocity", scene.data().qvel()[0], 0.0, 0.01);
}

/// The gym-aloha joint-position scene loads from the assets directory with 16 joint
/// actuators (per arm 6 joints and 2 fingers). Ramping both waists by 0.5 rad, both
/// wrist rolls and all fingers to the ends of their ranges over 1 s moves the arms
/// there, and no limited joint leaves its range on the way.
#[test]
fn aloha_scene_tracks_targets_within_joint_limits() {
    let path = assets().scene("bimanual_viperx_transfer_cube.xml").unwrap();
    let mut scene = Scene::from_file(&path).unwrap();
    scene.reset_to_keyframe(0).unwrap();
    let model = scene.model();
    assert_eq!(model.ffi().nu, 16, "actuators");
    assert_eq!(model.ffi().opt.timestep, 0.002, "timestep");

    let ctrl_ranges: Vec<[f64; 2]> = model.actuator_ctrlrange().to_vec();
    let joint_ranges: Vec<[f64; 2]> = model.jnt_range().to_vec();
    let limited: Vec<bool> = model.jnt_limited().to_vec();
    let qposadr: Vec<usize> = model.jnt_qposadr().iter().map(|&a| a as usize).collect();
    let actuated: Vec<usize> = scene.actuator_joint_qpos().into_iter().map(Option::unwrap).collect();

    let start: Vec<f64> = actuated.iter().map(|&adr| scene.data().qpos()[adr]).collect();
    // Per arm: waist +0.5, wrist_rotate and both fingers to their upper bound.
    let goal: Vec<f64> = (0..16)
        .map(|i| match i % 8 {
            0 => start[i] + 0.5,
            5..=7 => ctrl_ranges[i][1],
            _ => start[i],
        })
        .collect();
    let mut worst = 0.0f64;
    for step in 1..=100 {
        let frac = (f64::from(step) / 50.0).min(1.0);
        for i in 0..16 {
            scene.data_mut().ctrl_mut()[i] = start[i] + frac * (goal[i] - start[i]);
        }
        scene.step(10);
        for (j, range) in joint_ranges.iter().enumerate().filter(|(j, _)| limited[*j]) {
            let q = scene.data().qpos()[qposadr[j]];
            worst = worst.max(range[0] - q).max(q - range[1]);
        }
    }
    // Joint limits are soft constraints: a servo aimed at the stop presses ~0.01 into it.
    assert!(worst < 0.02, "a joint left its range by {worst}");
    for i in [0, 5, 6, 8, 13, 14] {
        let tol = if i % 8 >= 6 { 0.003 } else { 0.05 };
        assert_close(&format!("actuator {i} at its goal"), scene.data().qpos()[actuated[i]], goal[i], tol);
    }
}

/// A model that does not parse names its origin in the error.
#[test]
fn bad_mjcf_names_its_origin() {
    let err = Scene::from_xml_str("inline test model", "<mujoco><worldbody><body>").unwrap_err();
    let message = err.to_string();
    assert!(message.starts_with("inline test model: MuJoCo could not load the model"), "{message}");
}
