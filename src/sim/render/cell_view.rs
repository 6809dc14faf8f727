//! The cell renderer: the static scene (table, board, bins) rendered once per camera into a background, and per
//! frame only the screen tiles that moving things (objects, their contact shadows, the arm) can touch.

use super::geometry::{cup_wall, Hit, Solid};
use super::illuminant::{Illuminant, ToneTables};
use super::raster::{par_bands, par_rows, sample_rays, Dir, Image, Noise, SAMPLES};
use super::scene::{arm_solids, illumination, table_albedo, ArmState, Bin, Board, Light, Object, BIN_ALBEDO};
use super::NOISE_SIGMA;
use crate::kinematics::Kinematics;
use crate::projection::{Camera, Distortion, Intrinsics, ProjectionError};
use nalgebra::{Isometry3, Matrix3, Point2, Point3, Vector2, Vector3};

/// The static cell, in the robot frame (mm, z up, table at z = 0).
#[derive(Clone, Debug, PartialEq)]
pub struct CellScene {
    pub robot_from_board: Isometry3<f64>,
    pub board: Board,
    pub bins: Vec<Bin>,
    /// The arm's geometry, for drawing it.
    pub kinematics: Kinematics,
}

/// The default cell camera's position in the board frame (mm): 365 mm along board +x, 180 mm up (board -z).
pub const DEFAULT_CAMERA_EYE_BOARD_MM: [f64; 3] = [365.0, 0.0, -180.0];

/// The report's webcam above the default board: `DEFAULT_CAMERA_EYE_BOARD_MM`, looking at the board's centre,
/// image up towards the sky. A pinhole model with fx = fy = 900 px at 1280 px wide (scaled with the width), the
/// principal point a few pixels off centre and mild barrel distortion.
pub fn default_cell_camera(robot_from_board: &Isometry3<f64>, width: u32, height: u32) -> Camera {
    let scale = f64::from(width) / 1280.0;
    let intrinsics = Intrinsics {
        fx: 900.0 * scale,
        fy: 900.0 * scale,
        cx: (f64::from(width) - 1.0) / 2.0 + 6.5 * scale,
        cy: (f64::from(height) - 1.0) / 2.0 - 4.0 * scale,
        width,
        height,
        distortion: Distortion::Pinhole { k1: -0.05, k2: 0.012, p1: 0.0004, p2: -0.0003, k3: 0.0 },
    };
    let eye = robot_from_board * Point3::from(DEFAULT_CAMERA_EYE_BOARD_MM);
    let target = robot_from_board * Board::DEFAULT_CELL.center();
    Camera::look_at(intrinsics, &eye, &target, &(robot_from_board.rotation * -Vector3::z()))
}

/// Pixels per side of the tiles that are re-rendered when something moving may cover them.
const TILE: usize = 16;
/// Screen-space margin (pixels) around a projected bounding box: covers the bulge of straight edges under distortion.
const BOX_MARGIN_PX: f64 = 3.0;
/// Contact shadows: how dark the table gets right under an object, and how far (in occluder radii) they reach.
const SHADOW_STRENGTH: f64 = 0.6;
const SHADOW_REACH: f64 = 2.5;
/// The floor of a bin, shaded by its walls.
const BIN_FLOOR_SHADE: f32 = 0.6;
/// What rays that miss everything see (only above the horizon).
const SKY: [f32; 3] = [60.0, 62.0, 66.0];

/// One moving solid of a frame.
struct Prim {
    solid: Solid,
    /// A sphere around the solid (centre, squared radius): rays that miss it skip the exact test.
    bound: (Point3<f64>, f64),
    albedo: [f32; 3],
    /// Centre and radius of the sphere that darkens the table around an object (the arm casts none).
    occluder: Option<(Point3<f64>, f64)>,
}

impl Prim {
    fn new(solid: Solid, albedo: [f32; 3], occluder: Option<(Point3<f64>, f64)>) -> Prim {
        let bound = (solid.center(), solid.bounding_radius().powi(2));
        Prim { solid, bound, albedo, occluder }
    }

    /// The ray's hit with the solid, if any.
    fn intersect(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        let (c, r2) = self.bound;
        let oc = c - o;
        let along = oc.dot(d);
        if oc.norm_squared() - along * along > r2 {
            return None;
        }
        self.solid.intersect(o, d)
    }

    /// A box containing the solid and the table area its shadow darkens: an axis-aligned one for an object that
    /// casts a shadow, the solid's own oriented box for the arm's parts (which cast none), as its centre, unit axes
    /// and half extents.
    fn bounds(&self) -> (Point3<f64>, Matrix3<f64>, Vector3<f64>) {
        let Some((c, r)) = self.occluder else { return self.solid.oriented_bounds() };
        let (mut lo, mut hi) = self.solid.bounds();
        let reach = Vector3::new(SHADOW_REACH * r, SHADOW_REACH * r, 0.0);
        lo = lo.inf(&(Point3::new(c.x, c.y, 0.0) - reach));
        hi = hi.sup(&(Point3::new(c.x, c.y, 0.0) + reach));
        (nalgebra::center(&lo, &hi), Matrix3::identity(), (hi - lo) / 2.0)
    }

    /// The fraction of light left at table point `p` under this object: the solid angle of the occluding sphere,
    /// tapered to zero at SHADOW_REACH radii so the tile borders never show.
    fn shadow(&self, p: &Point3<f64>) -> f64 {
        let Some((c, r)) = self.occluder else { return 1.0 };
        let h = c.z - p.z;
        if h <= 0.0 {
            return 1.0;
        }
        let form = |d2: f64| r * r * h / (d2 * d2.sqrt());
        let rim = SHADOW_REACH * r;
        let occ = form((c - p).norm_squared()) - form(rim * rim + h * h);
        1.0 - SHADOW_STRENGTH * occ.clamp(0.0, 1.0)
    }
}

/// Renders the cell from one fixed camera. Construction unprojects every subsample's ray once and renders the static
/// scene; [`CellRenderer::render`] then costs little more than the pixels moving things cover, plus noise. A clone
/// (to draw under another light, say) copies that work instead of doing it again.
#[derive(Clone)]
pub struct CellRenderer {
    camera: Camera,
    scene: CellScene,
    origin: Point3<f64>,
    light: Light,
    noise: Noise,
    /// Per subsample: the world-frame ray and the distance to the static scene (infinite where it sees the sky).
    rays: Vec<Dir>,
    static_depth: Vec<f32>,
    /// Per pixel: the lit static scene, before noise.
    background: Vec<[f32; 3]>,
    /// Threads a frame is rendered on.
    threads: usize,
    /// The light's colour and the exposure, when not neutral.
    tone: Option<ToneTables>,
}

impl CellRenderer {
    /// The lamp of the default cell: above, to the side of the camera.
    pub const DEFAULT_LIGHT: Light = Light { toward: Vector3::new(0.25, -0.35, 1.0), brightness: 1.0 };

    /// Precompute the rays and the background of `scene` seen by `camera` (world frame = robot frame).
    pub fn new(camera: Camera, scene: CellScene) -> CellRenderer {
        CellRenderer::with_light(camera, scene, CellRenderer::DEFAULT_LIGHT)
    }

    /// As [`CellRenderer::new`] under another light (`toward` need not be normalized).
    pub fn with_light(camera: Camera, scene: CellScene, light: Light) -> CellRenderer {
        let world_from_camera = camera.camera_from_world.inverse().rotation.to_rotation_matrix();
        let rays = sample_rays(&camera.intrinsics, &world_from_camera);
        let w = camera.intrinsics.width as usize;
        let mut renderer = CellRenderer {
            camera,
            origin: camera.center(),
            light: Light { toward: light.toward.normalize(), ..light },
            noise: Noise::new(NOISE_SIGMA),
            static_depth: vec![f32::INFINITY; rays.len()],
            background: vec![[0.0; 3]; rays.len() / SAMPLES],
            rays,
            scene,
            threads: 2,
            tone: None,
        };
        let mut samples: Vec<(f32, [f32; 3])> = vec![(0.0, [0.0; 3]); renderer.rays.len()];
        par_rows(&mut samples, w * SAMPLES, |y, row| {
            for (i, s) in row.iter_mut().enumerate() {
                *s = renderer.static_sample(&renderer.ray(y * w * SAMPLES + i));
            }
        });
        for (i, px) in samples.chunks(SAMPLES).enumerate() {
            renderer.background[i] = mean(px.iter().map(|s| s.1));
        }
        renderer.static_depth = samples.iter().map(|s| s.0).collect();
        renderer
    }

    /// Renders frames on `threads` threads (default 2): one leaves a core to a control loop running beside it.
    pub fn with_threads(mut self, threads: usize) -> CellRenderer {
        self.threads = threads.max(1);
        self
    }

    /// Renders frames under `illuminant` (a colour temperature, tint and exposure; neutral changes nothing).
    pub fn with_illuminant(mut self, illuminant: Illuminant) -> CellRenderer {
        self.set_illuminant(illuminant);
        self
    }

    /// Renders the next frames under `illuminant`.
    pub fn set_illuminant(&mut self, illuminant: Illuminant) {
        self.tone = (!illuminant.is_neutral()).then(|| ToneTables::new(&illuminant));
    }

    /// The camera this renderer draws for.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The static scene.
    pub fn scene(&self) -> &CellScene {
        &self.scene
    }

    /// Ground truth: the exact pixel of a robot-frame point.
    pub fn pixel_of(&self, p_robot: &Point3<f64>) -> Result<Point2<f64>, ProjectionError> {
        self.camera.project_world(p_robot)
    }

    /// One frame with `objects` and, if given, the arm; `seed` picks the sensor noise (same seed, same bytes).
    pub fn render(&self, objects: &[Object], arm: Option<&ArmState>, seed: u64) -> Image {
        let mut prims: Vec<Prim> = objects
            .iter()
            .map(|o| Prim::new(o.solid(), o.color.to_f32(), Some((o.center_mm, o.occluder_radius()))))
            .collect();
        if let Some(arm) = arm {
            let solids = arm_solids(&self.scene.kinematics, arm);
            prims.extend(solids.into_iter().map(|(solid, albedo)| Prim::new(solid, albedo, None)));
        }
        let (w, h) = (self.camera.intrinsics.width as usize, self.camera.intrinsics.height as usize);
        let tiles_x = w.div_ceil(TILE);
        let words = prims.len().div_ceil(64).max(1);
        let mut masks = vec![0u64; tiles_x * h.div_ceil(TILE) * words];
        for (k, prim) in prims.iter().enumerate() {
            let Some([x0, y0, x1, y1]) = self.tile_range(prim.bounds()) else { continue };
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    masks[(ty * tiles_x + tx) * words + k / 64] |= 1 << (k % 64);
                }
            }
        }
        let mut bgr = vec![0u8; w * h * 3];
        par_bands(&mut bgr, w * 3, self.threads, |y, row| {
            let mut rng = Noise::row_rng(seed, y);
            let mut members = Vec::with_capacity(prims.len());
            for (x, out) in row.chunks_exact_mut(3).enumerate() {
                let pixel = y * w + x;
                if x % TILE == 0 {
                    let tile = &masks[((y / TILE) * tiles_x + x / TILE) * words..][..words];
                    members.clear();
                    members.extend((0..prims.len()).filter(|k| tile[k / 64] >> (k % 64) & 1 == 1).map(|k| &prims[k]));
                }
                let rgb =
                    if !members.is_empty() { self.dynamic_pixel(pixel, &members) } else { self.background[pixel] };
                let rgb = self.tone.as_ref().map_or(rgb, |t| t.apply(rgb));
                self.noise.write_bgr(&mut rng, rgb, out);
            }
        });
        Image { width: w as u32, height: h as u32, bgr }
    }

    /// Subsample `k`'s world ray (NaN where the pixel has none).
    fn ray(&self, k: usize) -> Vector3<f64> {
        Vector3::from(self.rays[k].map(f64::from))
    }

    /// The static scene along one ray: distance and lit colour.
    fn static_sample(&self, d: &Vector3<f64>) -> (f32, [f32; 3]) {
        if d.x.is_nan() {
            return (f32::INFINITY, [0.0; 3]);
        }
        let o = &self.origin;
        let table_t = if d.z < 0.0 { -o.z / d.z } else { f64::INFINITY };
        let wall = self
            .scene
            .bins
            .iter()
            .filter_map(|b| cup_wall(o, d, b.center_mm.x, b.center_mm.y, b.radius_mm, b.height_mm))
            .min_by(|a, b| a.t.total_cmp(&b.t))
            .filter(|hit| hit.t < table_t);
        if let Some(Hit { t, normal }) = wall {
            let p = o + d * t;
            return (t as f32, self.light.shade(BIN_ALBEDO, &normal, illumination(p.x, p.y)));
        }
        if table_t.is_infinite() {
            return (f32::INFINITY, SKY);
        }
        // The board lies on the table, or (misplaced) a little above it: its face is seen where the ray meets its
        // plane inside its outline, unless the table is nearer.
        if let Some((t, albedo)) = self.board_hit(o, d).filter(|(t, _)| *t <= table_t + 1e-6) {
            let p = o + d * t;
            let up = self.scene.robot_from_board.rotation * -Vector3::z();
            return (t as f32, self.light.shade(albedo, &up, illumination(p.x, p.y)));
        }
        let p = o + d * table_t;
        let in_bin = self.scene.bins.iter().any(|b| (p.xy() - b.center_mm).norm() < b.radius_mm);
        let albedo = if in_bin { BIN_ALBEDO.map(|c| c * BIN_FLOOR_SHADE) } else { table_albedo(p.x, p.y) };
        (table_t as f32, self.light.shade(albedo, &Vector3::z(), illumination(p.x, p.y)))
    }

    /// Where a ray from `o` meets the board's face (distance and albedo), if it does.
    fn board_hit(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<(f64, [f32; 3])> {
        let board_from_robot = self.scene.robot_from_board.inverse();
        let (ob, db) = (board_from_robot * o, board_from_robot * d);
        let t = -ob.z / db.z;
        if !(t.is_finite() && t > 0.0) {
            return None;
        }
        let p = ob + db * t;
        self.scene.board.albedo(p.x, p.y).map(|albedo| (t, albedo))
    }

    /// Whether a static point is on the table or the board's face (where contact shadows fall), not a bin's wall.
    fn on_floor(&self, p: &Point3<f64>) -> bool {
        let on_board = self.scene.robot_from_board.inverse_transform_point(p);
        p.z.abs() <= 0.05 || (on_board.z.abs() <= 0.05 && self.scene.board.albedo(on_board.x, on_board.y).is_some())
    }

    /// A pixel some moving solid may cover: each subsample takes the nearest solid in front of the static scene,
    /// or the background, darkened by contact shadows where it is the table (soft enough to evaluate once per
    /// pixel).
    fn dynamic_pixel(&self, pixel: usize, prims: &[&Prim]) -> [f32; 3] {
        let mut shadow = None;
        mean((0..SAMPLES).map(|s| {
            let k = pixel * SAMPLES + s;
            let d = self.ray(k);
            let bg = self.background[pixel];
            if d.x.is_nan() {
                return bg;
            }
            let static_t = f64::from(self.static_depth[k]);
            let nearest = prims
                .iter()
                .filter_map(|p| p.intersect(&self.origin, &d).map(|hit| (hit, p)))
                .filter(|(hit, _)| hit.t < static_t)
                .min_by(|a, b| a.0.t.total_cmp(&b.0.t));
            if let Some((hit, prim)) = nearest {
                let p = self.origin + d * hit.t;
                return self.light.shade(prim.albedo, &hit.normal, illumination(p.x, p.y));
            }
            let p = self.origin + d * static_t;
            if !static_t.is_finite() || !self.on_floor(&p) {
                return bg;
            }
            let light = *shadow.get_or_insert_with(|| prims.iter().map(|prim| prim.shadow(&p)).product::<f64>() as f32);
            bg.map(|c| c * light)
        }))
    }

    /// The tiles (x0, y0, x1, y1, inclusive) that a world box (centre, unit axes, half extents) can cover on
    /// screen: the projections of a 3x3x3 grid of its points, plus a margin; the whole image if any of them does not
    /// project, None if it is off screen.
    fn tile_range(&self, (center, axes, half): (Point3<f64>, Matrix3<f64>, Vector3<f64>)) -> Option<[usize; 4]> {
        let (w, h) = (self.camera.intrinsics.width as f64, self.camera.intrinsics.height as f64);
        let (mut min, mut max) =
            (Point2::new(f64::INFINITY, f64::INFINITY), Point2::new(f64::NEG_INFINITY, f64::NEG_INFINITY));
        for i in 0..27 {
            let f = Vector3::new((i % 3) as f64, (i / 3 % 3) as f64, (i / 9) as f64) - Vector3::repeat(1.0);
            let p = center + axes * half.component_mul(&f);
            match self.camera.project_world(&p) {
                Ok(px) => {
                    min = min.inf(&px);
                    max = max.sup(&px);
                }
                Err(_) => {
                    (min, max) = (Point2::new(0.0, 0.0), Point2::new(w, h));
                    break;
                }
            }
        }
        let (min, max) = (min - Vector2::repeat(BOX_MARGIN_PX), max + Vector2::repeat(BOX_MARGIN_PX));
        if max.x < 0.0 || max.y < 0.0 || min.x > w - 1.0 || min.y > h - 1.0 {
            return None;
        }
        let tile = |v: f64, size: f64| (v.clamp(0.0, size - 1.0) as usize) / TILE;
        Some([tile(min.x, w), tile(min.y, h), tile(max.x, w), tile(max.y, h)])
    }
}

/// The mean of SAMPLES colours.
pub(super) fn mean(colors: impl Iterator<Item = [f32; 3]>) -> [f32; 3] {
    let mut sum = [0.0f32; 3];
    for c in colors {
        for (s, v) in sum.iter_mut().zip(c) {
            *s += v;
        }
    }
    sum.map(|s| s / SAMPLES as f32)
}
