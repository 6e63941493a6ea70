//! Offscreen RGB rendering from the paper's "moved back" free camera.
//!
//! The renderer owns an EGL context, which is bound to the thread that made
//! it: create one per worker thread. Shadows and multisampling are off by
//! default; on a CPU (Mesa llvmpipe) that is about ten times faster.

use std::io::Write;
use std::path::Path;

use mujoco_rs::prelude::{MjData, MjModel, MjtObjBase, MjvCamera};
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use crate::EnvError;

/// What a frame looks like and how much it costs to render.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderConfig {
    pub width: u32,
    pub height: u32,
    /// Shadow maps (MetaWorld's own setting: 4096 px).
    pub shadows: bool,
    /// 4x multisampling (MetaWorld's own setting).
    pub multisample: bool,
    /// Hide the table's retaining walls, as the paper does.
    pub hide_table_borders: bool,
    pub camera: CameraPose,
}

impl Default for RenderConfig {
    fn default() -> Self {
        Self {
            width: 128,
            height: 128,
            shadows: false,
            multisample: false,
            hide_table_borders: true,
            camera: CameraPose::MOVED_BACK,
        }
    }
}

/// A free camera orbiting `lookat`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub lookat: [f64; 3],
    pub distance: f64,
    pub azimuth: f64,
    pub elevation: f64,
}

impl CameraPose {
    /// The paper's camera: the whole table and arm in view.
    pub const MOVED_BACK: CameraPose = CameraPose {
        lookat: [0.0, 0.65, 0.0],
        distance: 2.2,
        azimuth: 145.0,
        elevation: -25.0,
    };

    fn to_mjv(self, model: &MjModel) -> MjvCamera {
        let mut cam = MjvCamera::new_free(model);
        cam.lookat = self.lookat;
        cam.distance = self.distance;
        cam.azimuth = self.azimuth;
        cam.elevation = self.elevation;
        cam
    }
}

/// An upright, row-major RGB8 image.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<u8>,
}

impl RgbFrame {
    /// Number of distinct colours, a cheap check that a frame is not blank.
    pub fn distinct_colors(&self) -> usize {
        let mut seen: Vec<[u8; 3]> = self
            .pixels
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect();
        seen.sort_unstable();
        seen.dedup();
        seen.len()
    }

    /// Writes a PNG atomically: a temporary file beside `path`, then a rename.
    pub fn save_png(&self, path: &Path) -> Result<(), EnvError> {
        let write_err = |source| EnvError::Write {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(write_err)?;
        }
        let mut bytes = Vec::new();
        image::codecs::png::PngEncoder::new(&mut bytes)
            .write_image_rgb(&self.pixels, self.width, self.height)
            .map_err(|e| EnvError::Encode {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let tmp = path.with_extension("png.tmp");
        let mut file = std::fs::File::create(&tmp).map_err(write_err)?;
        file.write_all(&bytes).map_err(write_err)?;
        file.sync_all().map_err(write_err)?;
        std::fs::rename(&tmp, path).map_err(write_err)
    }
}

/// Small extension so encoding reads as one call.
trait WriteRgb {
    fn write_image_rgb(self, buf: &[u8], w: u32, h: u32) -> image::ImageResult<()>;
}

impl<W: Write> WriteRgb for image::codecs::png::PngEncoder<W> {
    fn write_image_rgb(self, buf: &[u8], w: u32, h: u32) -> image::ImageResult<()> {
        use image::ImageEncoder;
        self.write_image(buf, w, h, image::ExtendedColorType::Rgb8)
    }
}

/// Visibility group of the floor: shown in the colour pass, hidden in the
/// background pass. MetaWorld's assets use groups 0, 1 and 4 (4 holds the
/// collision meshes, hidden by default), so 3 and 5 are free.
const FLOOR_GROUP: i32 = 3;
/// Visibility group never drawn (the table's retaining walls).
const HIDDEN_GROUP: i32 = 5;

/// Which pixels show background (no geom, or the floor): where a
/// distractor video goes. Row-major, one entry per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BackgroundMask {
    pub width: u32,
    pub height: u32,
    pub background: Vec<bool>,
}

impl BackgroundMask {
    pub fn fraction(&self) -> f64 {
        self.background.iter().filter(|b| **b).count() as f64 / self.background.len().max(1) as f64
    }
}

/// Renders frames of one model from one camera.
///
/// The background mask comes from a second, depth-only pass with the floor
/// hidden: a pixel shows the floor or nothing exactly when, without the
/// floor, its ray hits nothing (every other geom is above the floor). This
/// is the segmentation pass's answer without needing MuJoCo's segmentation
/// flags, which the renderer does not expose.
pub struct FrameRenderer {
    renderer: MjRenderer,
    width: u32,
    height: u32,
    /// Depth (metres) beyond which a ray has hit nothing but the skybox.
    background_depth: f32,
}

impl FrameRenderer {
    /// Applies the visual settings to `model` (they are read when the GL
    /// context is made; none of them affects physics) and creates the
    /// offscreen context.
    pub fn new(model: &mut MjModel, config: &RenderConfig) -> Result<Self, EnvError> {
        let (width, height) = (config.width, config.height);
        if width == 0 || height == 0 {
            return Err(EnvError::ZeroImageSize { width, height });
        }
        let global = &model.vis().global;
        let (max_width, max_height) = (global.offwidth as u32, global.offheight as u32);
        if width > max_width || height > max_height {
            return Err(EnvError::ImageTooLarge {
                width,
                height,
                max_width,
                max_height,
            });
        }
        let quality = &mut model.vis_mut().quality;
        if !config.shadows {
            quality.shadowsize = 0;
        }
        if !config.multisample {
            quality.offsamples = 0;
        }
        assign_visibility_groups(model, config.hide_table_borders);
        let mut opts = mujoco_rs::prelude::MjvOption::default();
        opts.geomgroup[HIDDEN_GROUP as usize] = 0;
        // Creating EGL contexts from several threads at once is where GL
        // drivers are least tested; contexts are made one at a time.
        static CONTEXT_CREATION: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _serialised = CONTEXT_CREATION.lock().unwrap_or_else(|p| p.into_inner());
        let renderer = MjRenderer::builder()
            .width(width)
            .height(height)
            .camera(config.camera.to_mjv(model))
            .opts(opts)
            .depth(true)
            .build(model)
            .map_err(|e| EnvError::Render(e.to_string()))?;
        // The skybox is drawn at tens of model extents (between half the far
        // plane and the far plane); every geom is within a few extents.
        let background_depth = 10.0 * model.stat().extent as f32;
        Ok(Self {
            renderer,
            width,
            height,
            background_depth,
        })
    }

    /// Renders the current state of `data`.
    pub fn render<M: ModelType>(&mut self, data: &mut MjData<M>) -> Result<RgbFrame, EnvError> {
        self.pass(data, true)?;
        let pixels = self
            .renderer
            .rgb_flat()
            .ok_or_else(|| EnvError::Render("RGB output is disabled".into()))?
            .to_vec();
        Ok(RgbFrame {
            width: self.width,
            height: self.height,
            pixels,
        })
    }

    /// Renders the frame and the mask of its background pixels.
    pub fn render_with_background<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
    ) -> Result<(RgbFrame, BackgroundMask), EnvError> {
        let frame = self.render(data)?;
        self.pass(data, false)?;
        let depth = self
            .renderer
            .depth_flat()
            .ok_or_else(|| EnvError::Render("depth output is disabled".into()))?;
        let mask = BackgroundMask {
            width: self.width,
            height: self.height,
            background: depth.iter().map(|d| *d >= self.background_depth).collect(),
        };
        Ok((frame, mask))
    }

    fn pass<M: ModelType>(
        &mut self,
        data: &mut MjData<M>,
        show_floor: bool,
    ) -> Result<(), EnvError> {
        let render_err = |e: mujoco_rs::renderer::RendererError| EnvError::Render(e.to_string());
        self.renderer.opts_mut().geomgroup[FLOOR_GROUP as usize] = u8::from(show_floor);
        self.renderer.sync_data(data).map_err(render_err)?;
        self.renderer.render().map_err(render_err)
    }
}

/// Puts the floor in its own group, and the table's retaining walls in the
/// never-drawn group when asked (their collisions are untouched: groups only
/// affect drawing).
fn assign_visibility_groups(model: &mut MjModel, hide_table_borders: bool) {
    let floor = model.name_to_id(MjtObjBase::mjOBJ_GEOM, "floor");
    let walls = model.name_to_id(MjtObjBase::mjOBJ_BODY, "RetainingWall");
    let bodies: Vec<i32> = model.geom_bodyid().to_vec();
    let groups = model.geom_group_mut();
    if let Some(floor) = floor {
        groups[floor] = FLOOR_GROUP;
    }
    if let (true, Some(walls)) = (hide_table_borders, walls) {
        for (geom, body) in bodies.iter().enumerate() {
            if *body as usize == walls {
                groups[geom] = HIDDEN_GROUP;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Task;

    /// The reach scene loads, steps, and renders a frame with real content.
    #[test]
    fn reach_steps_and_renders_a_non_blank_frame() {
        let mut model = Task::Reach.load_model().expect("reach XML loads");
        let mut renderer = FrameRenderer::new(&mut model, &RenderConfig::default()).unwrap();
        let mut data = MjData::new(&model);
        let t0 = data.time();
        for _ in 0..50 {
            data.step();
        }
        assert!(data.time() > t0, "simulation time must advance");
        let frame = renderer.render(&mut data).unwrap();
        assert_eq!(frame.pixels.len(), 128 * 128 * 3);
        // A blank or single-colour buffer (failed GL context) has 1-2 colours;
        // the table, arm and floor give hundreds.
        assert!(
            frame.distinct_colors() > 100,
            "{} colours",
            frame.distinct_colors()
        );
    }

    /// Sky and floor are about half the frame from the moved-back camera;
    /// the mask marks them and nothing of the arm.
    #[test]
    fn background_mask_covers_sky_and_floor_only() {
        let mut model = Task::Reach.load_model().unwrap();
        let mut renderer = FrameRenderer::new(&mut model, &RenderConfig::default()).unwrap();
        let mut data = MjData::new(&model);
        data.forward();
        let (frame, mask) = renderer.render_with_background(&mut data).unwrap();
        let fraction = mask.fraction();
        assert!(
            (0.3..0.75).contains(&fraction),
            "background fraction {fraction}"
        );
        // The top-left corner is sky; the image centre is table or arm.
        assert!(mask.background[0]);
        let centre = (64 * 128 + 64) as usize;
        assert!(!mask.background[centre]);
        assert_eq!(frame.pixels.len(), 3 * mask.background.len());
    }

    #[test]
    fn too_large_image_is_refused_with_the_limit() {
        let mut model = Task::Reach.load_model().unwrap();
        let cfg = RenderConfig {
            width: 4096,
            height: 4096,
            ..RenderConfig::default()
        };
        let err = FrameRenderer::new(&mut model, &cfg)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("4096x4096") && err.contains("--img-size"),
            "{err}"
        );
    }
}
