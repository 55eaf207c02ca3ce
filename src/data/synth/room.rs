//! Procedural rooms: a rectangular room with textured walls, floor and ceiling, furnished with objects of the 18
//! ScanNet classes built from textured boxes with class-typical sizes and palettes, placed without
//! interpenetration, and a scanning camera path at head height.

use nalgebra::Vector3;

use crate::data::classes::label::*;
use crate::geometry::Aabb;
use crate::geometry::camera::look_at;
use crate::tensor::SeededRng;

/// Surface patterns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// One colour.
    Plain,
    /// Checkerboard of `scale` metres.
    Checker,
    /// Stripes across the first in-plane axis.
    Stripes,
    /// Planks along the first in-plane axis, each with its own tint.
    Planks,
    /// Blocky value noise.
    Noise,
}

/// A surface material: two colours mixed by a pattern.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Main colour (linear RGB in [0, 1]).
    pub base: [f32; 3],
    /// Second colour.
    pub alt: [f32; 3],
    /// Pattern.
    pub pattern: Pattern,
    /// Pattern period in metres.
    pub scale: f32,
    /// Per-material hash seed.
    pub seed: u32,
}

/// One textured box of an object.
#[derive(Clone, Copy, Debug)]
pub struct Part {
    /// Its extent in the aligned frame.
    pub aabb: Aabb,
    /// Its material.
    pub material: Material,
}

/// A furnished object: a ScanNet label and its parts.
#[derive(Clone, Debug)]
pub struct Object {
    /// ScanNet label (0..18).
    pub label: usize,
    /// The boxes it is made of.
    pub parts: Vec<Part>,
}

impl Object {
    /// The ground-truth box: the union of the parts' extents.
    pub fn aabb(&self) -> Aabb {
        self.parts
            .iter()
            .skip(1)
            .fold(self.parts[0].aabb, |a, p| a.union(&p.aabb))
    }
}

/// A generated room in the aligned frame: x in [-sx/2, sx/2], y in [-sy/2, sy/2], floor z = 0, ceiling z = h.
#[derive(Clone, Debug)]
pub struct Room {
    /// (sx, sy, height) in metres.
    pub size: [f64; 3],
    /// Materials of walls y-, x+, y+, x-.
    pub walls: [Material; 4],
    /// Floor material.
    pub floor: Material,
    /// Ceiling material.
    pub ceiling: Material,
    /// The furniture.
    pub objects: Vec<Object>,
}

impl Room {
    /// The room's interior as a box.
    pub fn interior(&self) -> Aabb {
        Aabb {
            min: [-self.size[0] / 2.0, -self.size[1] / 2.0, 0.0],
            max: [self.size[0] / 2.0, self.size[1] / 2.0, self.size[2]],
        }
    }
}

fn jitter(rng: &mut SeededRng, c: [f32; 3], amount: f64) -> [f32; 3] {
    c.map(|v| (v as f64 + rng.uniform_range(-amount, amount)).clamp(0.02, 0.98) as f32)
}

fn material(
    rng: &mut SeededRng,
    base: [f32; 3],
    alt: [f32; 3],
    pattern: Pattern,
    scale: f32,
) -> Material {
    Material {
        base: jitter(rng, base, 0.06),
        alt: jitter(rng, alt, 0.06),
        pattern,
        scale,
        seed: rng.next_u64() as u32,
    }
}

fn bx(x0: f64, y0: f64, z0: f64, x1: f64, y1: f64, z1: f64, m: Material) -> Part {
    Part {
        aabb: Aabb {
            min: [x0.min(x1), y0.min(y1), z0.min(z1)],
            max: [x0.max(x1), y0.max(y1), z0.max(z1)],
        },
        material: m,
    }
}

/// Class palettes: (base, alt, pattern, scale).
fn palette(label: usize) -> ([f32; 3], [f32; 3], Pattern, f32) {
    match label {
        CABINET => (
            [0.55, 0.35, 0.2],
            [0.45, 0.28, 0.15],
            Pattern::Stripes,
            0.25,
        ), // cabinet
        BED => ([0.25, 0.35, 0.7], [0.9, 0.9, 0.95], Pattern::Checker, 0.3), // bed
        CHAIR => ([0.75, 0.15, 0.12], [0.55, 0.1, 0.08], Pattern::Plain, 0.1), // chair
        SOFA => ([0.2, 0.5, 0.25], [0.15, 0.4, 0.2], Pattern::Noise, 0.15),  // sofa
        TABLE => ([0.8, 0.65, 0.4], [0.7, 0.55, 0.32], Pattern::Planks, 0.12), // table
        DOOR => ([0.4, 0.22, 0.1], [0.3, 0.16, 0.07], Pattern::Planks, 0.2), // door
        WINDOW => (
            [0.65, 0.85, 1.0],
            [0.95, 0.95, 0.95],
            Pattern::Checker,
            0.35,
        ), // window
        BOOKSHELF => ([0.3, 0.2, 0.12], [0.8, 0.7, 0.2], Pattern::Stripes, 0.06), // bookshelf
        PICTURE => ([0.9, 0.6, 0.1], [0.2, 0.3, 0.8], Pattern::Noise, 0.08), // picture
        COUNTER => ([0.6, 0.6, 0.62], [0.45, 0.45, 0.48], Pattern::Noise, 0.05), // counter
        DESK => ([0.9, 0.8, 0.6], [0.3, 0.3, 0.3], Pattern::Plain, 0.1),     // desk
        CURTAIN => ([0.55, 0.2, 0.6], [0.45, 0.15, 0.5], Pattern::Stripes, 0.1), // curtain
        REFRIGERATOR => ([0.92, 0.93, 0.95], [0.7, 0.72, 0.75], Pattern::Plain, 0.1), // refrigerator
        SHOWER_CURTAIN => ([0.2, 0.75, 0.8], [0.9, 0.95, 0.95], Pattern::Stripes, 0.15), // shower curtain
        TOILET => ([0.97, 0.97, 0.97], [0.85, 0.85, 0.9], Pattern::Plain, 0.1),          // toilet
        SINK => ([0.75, 0.78, 0.82], [0.55, 0.55, 0.6], Pattern::Checker, 0.1),          // sink
        BATHTUB => ([0.95, 0.97, 1.0], [0.6, 0.75, 0.9], Pattern::Stripes, 0.3),         // bathtub
        _ => (
            [0.1, 0.35, 0.15],
            [0.05, 0.05, 0.05],
            Pattern::Stripes,
            0.08,
        ), // garbage bin
    }
}

fn class_material(rng: &mut SeededRng, label: usize) -> Material {
    let (b, a, p, s) = palette(label);
    material(rng, b, a, p, s)
}

/// Builds a floor object of `label` with footprint [x0, x1] x [y0, y1]; `back` is the side facing a wall
/// (0: y-, 1: x+, 2: y+, 3: x-), used for headboards, backs and tanks.
#[allow(clippy::too_many_lines)] // one `match` over the furniture classes, an arm per object kind (docs/architecture.md, "Long functions")
fn floor_object(rng: &mut SeededRng, label: usize, fp: [f64; 4], h: f64, back: usize) -> Object {
    let [x0, y0, x1, y1] = fp;
    let m = class_material(rng, label);
    let dark = material(
        rng,
        [0.15, 0.12, 0.1],
        [0.1, 0.08, 0.06],
        Pattern::Plain,
        0.1,
    );
    // a slab of thickness t along the back side
    let back_slab = |t: f64, z0: f64, z1: f64, mat: Material| match back {
        0 => bx(x0, y0, z0, x1, y0 + t, z1, mat),
        1 => bx(x1 - t, y0, z0, x1, y1, z1, mat),
        2 => bx(x0, y1 - t, z0, x1, y1, z1, mat),
        _ => bx(x0, y0, z0, x0 + t, y1, z1, mat),
    };
    let legs = |top: f64, s: f64, mat: Material| -> Vec<Part> {
        vec![
            bx(x0, y0, 0.0, x0 + s, y0 + s, top, mat),
            bx(x1 - s, y0, 0.0, x1, y0 + s, top, mat),
            bx(x0, y1 - s, 0.0, x0 + s, y1, top, mat),
            bx(x1 - s, y1 - s, 0.0, x1, y1, top, mat),
        ]
    };
    let mut parts = Vec::new();
    match label {
        BED => {
            // bed: frame, mattress, headboard
            parts.push(bx(x0, y0, 0.0, x1, y1, 0.3, dark));
            parts.push(bx(
                x0 + 0.03,
                y0 + 0.03,
                0.3,
                x1 - 0.03,
                y1 - 0.03,
                h * 0.55,
                m,
            ));
            parts.push(back_slab(0.07, 0.0, h, dark));
        }
        CHAIR => {
            let seat = 0.45;
            parts.extend(legs(seat - 0.04, 0.04, dark));
            parts.push(bx(x0, y0, seat - 0.04, x1, y1, seat, m));
            parts.push(back_slab(0.05, seat, h, m));
        }
        SOFA => {
            parts.push(bx(x0, y0, 0.0, x1, y1, 0.42, m));
            parts.push(back_slab(0.2, 0.42, h, m));
            let arm = 0.15;
            if back % 2 == 0 {
                parts.push(bx(x0, y0, 0.42, x0 + arm, y1, 0.62, m));
                parts.push(bx(x1 - arm, y0, 0.42, x1, y1, 0.62, m));
            } else {
                parts.push(bx(x0, y0, 0.42, x1, y0 + arm, 0.62, m));
                parts.push(bx(x0, y1 - arm, 0.42, x1, y1, 0.62, m));
            }
        }
        TABLE | DESK => {
            parts.push(bx(x0, y0, h - 0.04, x1, y1, h, m));
            parts.extend(legs(h - 0.04, 0.05, if label == DESK { dark } else { m }));
            if label == DESK {
                // a drawer block under one end of the desk
                let w = (x1 - x0).min(y1 - y0) * 0.8;
                parts.push(bx(
                    x0,
                    y0,
                    0.05,
                    x0 + w.min(x1 - x0),
                    y0 + w.min(y1 - y0),
                    h - 0.1,
                    m,
                ));
            }
        }
        BOOKSHELF => {
            // bookshelf: back, sides, shelves and books
            parts.push(back_slab(0.02, 0.0, h, dark));
            let (a0, a1, along_x) = if back % 2 == 0 {
                (x0, x1, true)
            } else {
                (y0, y1, false)
            };
            let side = |a: f64, b: f64| {
                if along_x {
                    bx(a, y0, 0.0, b, y1, h, m)
                } else {
                    bx(x0, a, 0.0, x1, b, h, m)
                }
            };
            parts.push(side(a0, a0 + 0.03));
            parts.push(side(a1 - 0.03, a1));
            let n = 4 + rng.below(2);
            for s in 0..=n {
                let z = h * s as f64 / (n as f64 + 0.3);
                parts.push(if along_x {
                    bx(a0, y0, z, a1, y1, z + 0.025, m)
                } else {
                    bx(x0, a0, z, x1, a1, z + 0.025, m)
                });
                if s < n {
                    let book = material(
                        rng,
                        [0.7, 0.2, 0.2],
                        [0.2, 0.3, 0.7],
                        Pattern::Stripes,
                        0.04,
                    );
                    let bh = (h / (n as f64 + 0.3) - 0.06).max(0.1) * rng.uniform_range(0.6, 0.95);
                    let (b0, b1) = (
                        a0 + 0.05,
                        a0 + 0.05 + (a1 - a0 - 0.1) * rng.uniform_range(0.4, 0.9),
                    );
                    parts.push(if along_x {
                        bx(
                            b0,
                            y0 + 0.03,
                            z + 0.025,
                            b1,
                            y1 - 0.02,
                            z + 0.025 + bh,
                            book,
                        )
                    } else {
                        bx(
                            x0 + 0.03,
                            b0,
                            z + 0.025,
                            x1 - 0.02,
                            b1,
                            z + 0.025 + bh,
                            book,
                        )
                    });
                }
            }
        }
        COUNTER => {
            parts.push(bx(
                x0,
                y0,
                0.0,
                x1,
                y1,
                h - 0.04,
                material(
                    rng,
                    [0.5, 0.35, 0.25],
                    [0.4, 0.3, 0.2],
                    Pattern::Stripes,
                    0.4,
                ),
            ));
            parts.push(bx(x0, y0, h - 0.04, x1, y1, h, m));
        }
        REFRIGERATOR => {
            parts.push(bx(x0, y0, 0.0, x1, y1, h, m));
        }
        TOILET => {
            // toilet: bowl and tank at the back
            let tank = 0.2;
            let (bx0, by0, bx1, by1) = match back {
                0 => (x0 + 0.03, y0 + tank, x1 - 0.03, y1),
                1 => (x0, y0 + 0.03, x1 - tank, y1 - 0.03),
                2 => (x0 + 0.03, y0, x1 - 0.03, y1 - tank),
                _ => (x0 + tank, y0 + 0.03, x1, y1 - 0.03),
            };
            parts.push(bx(bx0, by0, 0.0, bx1, by1, 0.42, m));
            parts.push(back_slab(tank, 0.35, h, m));
        }
        SINK => {
            parts.push(bx(
                x0,
                y0,
                0.0,
                x1,
                y1,
                h - 0.06,
                material(rng, [0.85, 0.85, 0.8], [0.7, 0.7, 0.7], Pattern::Plain, 0.1),
            ));
            parts.push(bx(x0, y0, h - 0.06, x1, y1, h, m));
        }
        BATHTUB => {
            parts.push(bx(x0, y0, 0.0, x1, y1, h, m));
        }
        SHOWER_CURTAIN => {
            parts.push(bx(x0, y0, 0.05, x1, y1, h, m));
        }
        _ => {
            // cabinet, garbage bin and anything else: one box
            parts.push(bx(x0, y0, 0.0, x1, y1, h, m));
        }
    }
    Object { label, parts }
}

/// Class-typical (width along the wall, depth from the wall, height) ranges, and whether it stands against a
/// wall.
fn floor_dims(label: usize) -> ([f64; 2], [f64; 2], [f64; 2], bool) {
    match label {
        CABINET => ([0.6, 1.2], [0.4, 0.6], [0.8, 1.2], true),
        BED => ([1.4, 1.9], [1.9, 2.1], [0.9, 1.1], true),
        CHAIR => ([0.45, 0.55], [0.45, 0.55], [0.8, 1.0], false),
        SOFA => ([1.6, 2.1], [0.8, 0.95], [0.75, 0.9], true),
        TABLE => ([0.8, 1.5], [0.6, 1.0], [0.7, 0.78], false),
        BOOKSHELF => ([0.8, 1.2], [0.3, 0.4], [1.5, 1.85], true),
        COUNTER => ([1.2, 2.2], [0.55, 0.65], [0.88, 0.92], true),
        DESK => ([1.0, 1.5], [0.6, 0.75], [0.72, 0.76], true),
        REFRIGERATOR => ([0.7, 0.85], [0.65, 0.75], [1.65, 1.85], true),
        SHOWER_CURTAIN => ([1.0, 1.4], [0.03, 0.05], [1.8, 1.9], false),
        TOILET => ([0.38, 0.45], [0.6, 0.7], [0.72, 0.8], true),
        SINK => ([0.5, 0.65], [0.45, 0.55], [0.82, 0.88], true),
        BATHTUB => ([1.5, 1.7], [0.7, 0.8], [0.5, 0.6], true),
        _ => ([0.28, 0.4], [0.28, 0.4], [0.4, 0.7], false),
    }
}

/// Classes that hang on or sit in a wall.
const WALL_CLASSES: [usize; 4] = [DOOR, WINDOW, PICTURE, CURTAIN];
/// Classes that stand on the floor.
const FLOOR_CLASSES: [usize; 14] = [
    CABINET,
    BED,
    CHAIR,
    SOFA,
    TABLE,
    BOOKSHELF,
    COUNTER,
    DESK,
    REFRIGERATOR,
    SHOWER_CURTAIN,
    TOILET,
    SINK,
    BATHTUB,
    GARBAGE_BIN,
];

/// The seed of room `index` of a data set generated with `seed`: everything about the room (size, furniture,
/// camera path, pictures) is drawn from it, so two rooms with different keys share nothing.
pub fn room_key(seed: u64, index: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (index as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
        ^ 0x5EED
}

/// Generates room number `index` of a data set with `seed`: the same (seed, index) gives the same room.
/// Scene `index` is guaranteed a rotating subset of floor classes so that every class appears within a few
/// scenes.
pub fn generate_room(seed: u64, index: usize) -> (Room, SeededRng) {
    let mut rng = SeededRng::new(room_key(seed, index));
    let size = [
        rng.uniform_range(3.8, 5.6),
        rng.uniform_range(3.8, 5.6),
        rng.uniform_range(2.5, 2.8),
    ];
    let wall_base = [
        [0.85, 0.82, 0.75],
        [0.75, 0.8, 0.85],
        [0.85, 0.78, 0.7],
        [0.8, 0.85, 0.78],
    ][rng.below(4)];
    let wall_pat = [Pattern::Noise, Pattern::Stripes, Pattern::Plain][rng.below(3)];
    let wm = material(
        &mut rng,
        wall_base,
        [
            wall_base[0] - 0.08,
            wall_base[1] - 0.08,
            wall_base[2] - 0.08,
        ],
        wall_pat,
        0.4,
    );
    let walls = [wm, wm, wm, wm].map(|mut m| {
        m.seed = rng.next_u64() as u32;
        m
    });
    let floor = material(
        &mut rng,
        [0.55, 0.42, 0.3],
        [0.45, 0.33, 0.22],
        Pattern::Planks,
        0.18,
    );
    let ceiling = material(
        &mut rng,
        [0.93, 0.93, 0.9],
        [0.88, 0.88, 0.85],
        Pattern::Plain,
        1.0,
    );
    let room = Room {
        size,
        walls,
        floor,
        ceiling,
        objects: Vec::new(),
    };
    (room, rng)
}

/// The scanning camera path: `views` camera-to-world poses at head height on an ellipse, each looking across
/// the room at a point near the opposite wall.
pub fn camera_path(room: &Room, views: usize, rng: &mut SeededRng) -> Vec<nalgebra::Matrix4<f64>> {
    let [sx, sy, _] = room.size;
    let phase = rng.uniform_range(0.0, std::f64::consts::TAU);
    (0..views)
        .map(|i| {
            let th = phase
                + std::f64::consts::TAU * i as f64 / views.max(1) as f64
                + rng.uniform_range(-0.1, 0.1);
            let eye = Vector3::new(
                0.3 * sx * th.cos(),
                0.3 * sy * th.sin(),
                rng.uniform_range(1.35, 1.6),
            );
            let d = rng.uniform_range(-0.6, 0.6);
            let target = Vector3::new(
                -0.42 * sx * (th + d).cos(),
                -0.42 * sy * (th + d).sin(),
                rng.uniform_range(0.55, 0.9),
            );
            look_at(eye, target)
        })
        .collect()
}

/// Furnishes `room` with wall and floor objects that do not interpenetrate each other or come within 0.35 m
/// of a camera position.
#[allow(clippy::too_many_lines)] // the room's layout rules in the order they apply (docs/architecture.md, "Long functions")
pub fn furnish(room: &mut Room, index: usize, cameras: &[Vector3<f64>], rng: &mut SeededRng) {
    let [sx, sy, _] = room.size;
    let mut placed: Vec<Aabb> = Vec::new();
    let fits = |a: &Aabb, placed: &[Aabb]| {
        let grown = Aabb {
            min: a.min.map(|v| v - 0.02),
            max: a.max.map(|v| v + 0.02),
        };
        let cam_clear = cameras.iter().all(|c| {
            !Aabb {
                min: a.min.map(|v| v - 0.35),
                max: a.max.map(|v| v + 0.35),
            }
            .contains(c, 0.0)
        });
        cam_clear && placed.iter().all(|p| !grown.overlaps(p))
    };
    // wall objects: one door, 1-2 windows, 1-2 pictures, 0-1 curtain. Their depths from the wall follow ScanNet's
    // boxes, which include frames, sills and folds (doors, windows and curtains 0.15-0.3 m, pictures 6 cm),
    // not the few centimetres of a bare leaf or pane
    let mut wall_list = vec![DOOR, WINDOW, PICTURE];
    if rng.uniform() < 0.5 {
        wall_list.push(WINDOW);
    }
    if rng.uniform() < 0.6 {
        wall_list.push(PICTURE);
    }
    if rng.uniform() < 0.7 || index % 3 == 0 {
        wall_list.push(CURTAIN);
    }
    for &label in &wall_list {
        debug_assert!(WALL_CLASSES.contains(&label));
        for _attempt in 0..30 {
            let wall = rng.below(4);
            let (width, z0, z1, t) = match label {
                DOOR => (
                    rng.uniform_range(0.8, 0.95),
                    0.0,
                    rng.uniform_range(2.0, 2.1),
                    rng.uniform_range(0.15, 0.25),
                ),
                WINDOW => {
                    let z0 = rng.uniform_range(0.85, 1.0);
                    (
                        rng.uniform_range(0.8, 1.4),
                        z0,
                        z0 + rng.uniform_range(0.9, 1.2),
                        rng.uniform_range(0.15, 0.25),
                    )
                }
                PICTURE => {
                    let zc = rng.uniform_range(1.35, 1.65);
                    let hh = rng.uniform_range(0.3, 0.7) / 2.0;
                    (rng.uniform_range(0.4, 0.9), zc - hh, zc + hh, 0.06)
                }
                _ => (
                    rng.uniform_range(0.9, 1.6),
                    rng.uniform_range(0.1, 0.3),
                    rng.uniform_range(2.2, 2.4),
                    rng.uniform_range(0.15, 0.3),
                ),
            };
            let along = if wall % 2 == 0 { sx } else { sy };
            let a0 = rng.uniform_range(-along / 2.0 + 0.2, along / 2.0 - 0.2 - width);
            let a1 = a0 + width;
            let (x0, y0, x1, y1) = match wall {
                0 => (a0, -sy / 2.0, a1, -sy / 2.0 + t),
                1 => (sx / 2.0 - t, a0, sx / 2.0, a1),
                2 => (a0, sy / 2.0 - t, a1, sy / 2.0),
                _ => (-sx / 2.0, a0, -sx / 2.0 + t, a1),
            };
            let part = bx(x0, y0, z0, x1, y1, z1, class_material(rng, label));
            if fits(&part.aabb, &placed) {
                placed.push(part.aabb);
                let mut parts = vec![part];
                if label == WINDOW {
                    // a frame strip at the sill
                    let fm = material(
                        rng,
                        [0.95, 0.95, 0.95],
                        [0.9, 0.9, 0.9],
                        Pattern::Plain,
                        1.0,
                    );
                    parts.push(bx(x0, y0, z0, x1, y1, z0 + 0.05, fm));
                }
                room.objects.push(Object { label, parts });
                break;
            }
        }
    }
    // floor objects: a rotating guaranteed set plus random extras
    let mut floor_list: Vec<usize> = (0..4)
        .map(|k| FLOOR_CLASSES[(index * 4 + k) % FLOOR_CLASSES.len()])
        .collect();
    for _ in 0..(3 + rng.below(4)) {
        floor_list.push(FLOOR_CLASSES[rng.below(FLOOR_CLASSES.len())]);
    }
    if floor_list.contains(&4) && rng.uniform() < 0.8 {
        floor_list.extend([2, 2]);
    }
    for &label in &floor_list {
        let (wr, dr, hr, against) = floor_dims(label);
        for _attempt in 0..40 {
            let w = rng.uniform_range(wr[0], wr[1]);
            let d = rng.uniform_range(dr[0], dr[1]);
            let h = rng.uniform_range(hr[0], hr[1]);
            let (fp, back) = if against {
                let wall = rng.below(4);
                let along = if wall % 2 == 0 { sx } else { sy };
                if w > along - 0.3 {
                    continue;
                }
                let a0 = rng.uniform_range(-along / 2.0 + 0.05, along / 2.0 - 0.05 - w);
                let g = 0.01; // a small gap to the wall
                let fp = match wall {
                    0 => [a0, -sy / 2.0 + g, a0 + w, -sy / 2.0 + g + d],
                    1 => [sx / 2.0 - g - d, a0, sx / 2.0 - g, a0 + w],
                    2 => [a0, sy / 2.0 - g - d, a0 + w, sy / 2.0 - g],
                    _ => [-sx / 2.0 + g, a0, -sx / 2.0 + g + d, a0 + w],
                };
                (fp, wall)
            } else {
                let rot = rng.below(2) == 1;
                let (fw, fd) = if rot { (d, w) } else { (w, d) };
                let cx = rng.uniform_range(-sx / 2.0 + 0.3 + fw / 2.0, sx / 2.0 - 0.3 - fw / 2.0);
                let cy = rng.uniform_range(-sy / 2.0 + 0.3 + fd / 2.0, sy / 2.0 - 0.3 - fd / 2.0);
                (
                    [cx - fw / 2.0, cy - fd / 2.0, cx + fw / 2.0, cy + fd / 2.0],
                    rng.below(4),
                )
            };
            let obj = floor_object(rng, label, fp, h, back);
            let a = obj.aabb();
            if fits(&a, &placed) {
                placed.push(a);
                room.objects.push(obj);
                break;
            }
        }
    }
}
