//! Offscreen camera frames (MuJoCo's renderer on a headless EGL context), compressed
//! as PNG for `foxglove.CompressedImage`.

use flywheel_core::episode::Frame;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use mujoco_rs::wrappers::mj_visualization::MjvCamera;

use crate::sim::Scene;
use crate::{Error, Result};

/// How to render an episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RenderConfig {
    /// A named camera of the scene; `None` takes the task's default camera.
    pub camera: Option<String>,
    pub width: u32,
    pub height: u32,
    /// Render with every `every`-th control step's observation (1: every step).
    pub every: u32,
}

impl Default for RenderConfig {
    fn default() -> RenderConfig {
        RenderConfig { camera: None, width: 320, height: 240, every: 5 }
    }
}

/// A renderer bound to one scene's model, for one thread.
#[derive(Debug)]
pub struct Camera {
    renderer: MjRenderer,
    name: String,
    every: u32,
    width: u32,
    height: u32,
}

impl Camera {
    pub fn new(scene: &Scene, default_camera: &str, config: &RenderConfig) -> Result<Camera> {
        let name = config.camera.clone().unwrap_or_else(|| default_camera.to_owned());
        let id = scene
            .model()
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, &name)
            .ok_or_else(|| Error::MissingElement { what: "camera", name: name.clone() })?;
        let renderer = MjRenderer::builder()
            .width(config.width)
            .height(config.height)
            .camera(MjvCamera::new_fixed(id))
            .build(scene.model())
            .map_err(|err| Error::Render(format!("cannot create an offscreen context: {err:?}")))?;
        Ok(Camera { renderer, name, every: config.every.max(1), width: config.width, height: config.height })
    }

    /// Whether a frame is due with control step `step`'s observation.
    pub fn due(&self, step: u32) -> bool {
        step.is_multiple_of(self.every)
    }

    /// The camera's name, width and height.
    pub fn describe(&self) -> (&str, u32, u32) {
        (&self.name, self.width, self.height)
    }

    /// Renders the scene's current state: row-major RGB, 8 bits a channel, `width *
    /// height * 3` bytes.
    pub fn rgb(&mut self, scene: &mut Scene) -> Result<&[u8]> {
        self.renderer
            .sync_data(scene.data_for_rendering())
            .map_err(|err| Error::Render(format!("{err:?}")))?;
        self.renderer.render().map_err(|err| Error::Render(format!("{err:?}")))?;
        self.renderer.rgb_flat().ok_or_else(|| Error::Render("no RGB buffer".into()))
    }

    /// Renders the scene's current state as a PNG frame labelled with `step`.
    pub fn capture(&mut self, scene: &mut Scene, step: u32) -> Result<Frame> {
        let (width, height) = (self.width, self.height);
        let rgb = self.rgb(scene)?;
        let mut data = Vec::new();
        let mut encoder = png::Encoder::new(&mut data, width, height);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header().map_err(|err| Error::Render(err.to_string()))?;
        writer.write_image_data(rgb).map_err(|err| Error::Render(err.to_string()))?;
        writer.finish().map_err(|err| Error::Render(err.to_string()))?;
        Ok(Frame { step, camera: self.name.clone(), format: "png".into(), data })
    }
}
