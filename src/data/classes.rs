//! Class lists: the 18 ScanNet detection classes with their nyu40 ids (docs/reference.md, "ScanNet classes") and
//! the 17 ARKitScenes
//! classes (docs/reference.md, "ARKitScenes").

/// The 18 ScanNet classes in label order (the spelling "showercurtrain" is as in the reference code).
pub const SCANNET_CLASSES: [&str; 18] = [
    "cabinet",
    "bed",
    "chair",
    "sofa",
    "table",
    "door",
    "window",
    "bookshelf",
    "picture",
    "counter",
    "desk",
    "curtain",
    "refrigerator",
    "showercurtrain",
    "toilet",
    "sink",
    "bathtub",
    "garbagebin",
];

/// The ScanNet labels by name (indices into [`SCANNET_CLASSES`]), for code that builds or tests rooms.
pub mod label {
    /// `cabinet`
    pub const CABINET: usize = 0;
    /// `bed`
    pub const BED: usize = 1;
    /// `chair`
    pub const CHAIR: usize = 2;
    /// `sofa`
    pub const SOFA: usize = 3;
    /// `table`
    pub const TABLE: usize = 4;
    /// `door`
    pub const DOOR: usize = 5;
    /// `window`
    pub const WINDOW: usize = 6;
    /// `bookshelf`
    pub const BOOKSHELF: usize = 7;
    /// `picture`
    pub const PICTURE: usize = 8;
    /// `counter`
    pub const COUNTER: usize = 9;
    /// `desk`
    pub const DESK: usize = 10;
    /// `curtain`
    pub const CURTAIN: usize = 11;
    /// `refrigerator`
    pub const REFRIGERATOR: usize = 12;
    /// `shower_curtain`
    pub const SHOWER_CURTAIN: usize = 13;
    /// `toilet`
    pub const TOILET: usize = 14;
    /// `sink`
    pub const SINK: usize = 15;
    /// `bathtub`
    pub const BATHTUB: usize = 16;
    /// `garbage_bin`
    pub const GARBAGE_BIN: usize = 17;
}

/// nyu40 id of each ScanNet label.
pub const SCANNET_NYU40: [u32; 18] = [
    3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16, 24, 28, 33, 34, 36, 39,
];

/// The 17 ARKitScenes classes in label order.
pub const ARKIT_CLASSES: [&str; 17] = [
    "cabinet",
    "refrigerator",
    "shelf",
    "stove",
    "bed",
    "sink",
    "washer",
    "toilet",
    "bathtub",
    "oven",
    "dishwasher",
    "fireplace",
    "stool",
    "chair",
    "table",
    "tv_monitor",
    "sofa",
];

/// The ScanNet label of a nyu40 id, or None for ids outside the 18 classes (they are dropped).
pub fn scannet_label_of_nyu40(id: u32) -> Option<usize> {
    SCANNET_NYU40.iter().position(|&n| n == id)
}

/// The ARKit label of a class name, if it is one of the 17.
pub fn arkit_label(name: &str) -> Option<usize> {
    ARKIT_CLASSES.iter().position(|&n| n == name)
}

/// The ARKit class used when a synthetic ScanNet-class object is written in the ARKit layout (None: the
/// object stays in the images but is not annotated, as ARKitScenes has no such class).
pub fn arkit_of_scannet(label: usize) -> Option<usize> {
    let name = match SCANNET_CLASSES[label] {
        "bookshelf" => "shelf",
        "desk" => "table",
        n => n,
    };
    arkit_label(name)
}
