//! Neural-network building blocks: a parameter store with dotted PyTorch-style names, initialisers, and layers
//! (conv, linear, batch norm) that read their tensors from the store.

pub mod init;
pub mod layers;
pub mod weights;

use std::cell::RefCell;
use std::collections::HashMap;

use crate::error::{Error, Result};
use crate::tensor::{Float, Tensor};

/// What an entry of the store is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A learnable parameter (it may still be frozen).
    Param,
    /// A buffer (BN running statistics).
    Buffer,
}

/// One named tensor.
#[derive(Clone, Debug)]
pub struct Entry<T: Float> {
    /// Dotted name, e.g. `backbone.layer1.0.conv1.weight`.
    pub name: String,
    /// The value; a gradient-recording leaf when trainable.
    pub value: Tensor<T>,
    /// Parameter or buffer.
    pub kind: Kind,
    /// Whether it receives gradients.
    pub trainable: bool,
}

/// Parameters and buffers by dotted name, in registration order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore<T: Float> {
    entries: Vec<Entry<T>>,
    index: HashMap<String, usize>,
}

impl<T: Float> ParamStore<T> {
    /// An empty store.
    pub fn new() -> Self {
        Self {
            entries: Vec::new(),
            index: HashMap::new(),
        }
    }

    fn insert(&mut self, name: &str, value: Tensor<T>, kind: Kind, trainable: bool) {
        assert!(
            !self.index.contains_key(name),
            "parameter {name} registered twice"
        );
        let value = if trainable {
            value.detach().with_grad()
        } else {
            value.detach()
        };
        self.index.insert(name.to_string(), self.entries.len());
        self.entries.push(Entry {
            name: name.to_string(),
            value,
            kind,
            trainable,
        });
    }

    /// Registers a parameter.
    pub fn param(&mut self, name: &str, value: Tensor<T>, trainable: bool) {
        self.insert(name, value, Kind::Param, trainable);
    }

    /// Registers a buffer (never trainable).
    pub fn buffer(&mut self, name: &str, value: Tensor<T>) {
        self.insert(name, value, Kind::Buffer, false);
    }

    /// The tensor of `name`; panics if it is not registered (a programming error).
    pub fn get(&self, name: &str) -> Tensor<T> {
        match self.index.get(name) {
            Some(&i) => self.entries[i].value.clone(),
            None => panic!("no parameter named {name}"),
        }
    }

    /// True when `name` is registered.
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }

    /// Replaces the value of `name` (same shape), keeping its trainable flag.
    pub fn set(&mut self, name: &str, value: Tensor<T>) -> Result<()> {
        let i = *self
            .index
            .get(name)
            .ok_or_else(|| Error::msg(format!("unknown parameter {name}")))?;
        let e = &mut self.entries[i];
        if e.value.shape() != value.shape() {
            return Err(Error::msg(format!(
                "{name}: shape {:?} does not match {:?}",
                value.shape(),
                e.value.shape()
            )));
        }
        e.value = if e.trainable {
            value.detach().with_grad()
        } else {
            value.detach()
        };
        Ok(())
    }

    /// Stores `value` as it is, keeping its graph history (gradient checks substitute their leaves this way).
    pub fn set_tracked(&mut self, name: &str, value: Tensor<T>) {
        let i = *self
            .index
            .get(name)
            .unwrap_or_else(|| panic!("unknown parameter {name}"));
        assert_eq!(
            self.entries[i].value.shape(),
            value.shape(),
            "{name}: shape mismatch"
        );
        self.entries[i].value = value;
    }

    /// Freezes or unfreezes every parameter whose name starts with `prefix`.
    pub fn set_trainable(&mut self, prefix: &str, trainable: bool) {
        for e in self
            .entries
            .iter_mut()
            .filter(|e| e.kind == Kind::Param && e.name.starts_with(prefix))
        {
            e.trainable = trainable;
            e.value = if trainable {
                e.value.detach().with_grad()
            } else {
                e.value.detach()
            };
        }
    }

    /// All entries in registration order.
    pub fn entries(&self) -> &[Entry<T>] {
        &self.entries
    }

    /// Clears every gradient.
    pub fn zero_grad(&self) {
        for e in &self.entries {
            e.value.zero_grad();
        }
    }

    /// Total number of parameter elements (trainable, all).
    pub fn count(&self) -> (usize, usize) {
        let p = self.entries.iter().filter(|e| e.kind == Kind::Param);
        let all: usize = p.clone().map(|e| e.value.numel()).sum();
        let tr: usize = p.filter(|e| e.trainable).map(|e| e.value.numel()).sum();
        (tr, all)
    }

    /// The same store with every value converted to another element type.
    pub fn cast<U: Float>(&self) -> ParamStore<U> {
        let mut out = ParamStore::new();
        for e in &self.entries {
            out.insert(&e.name, e.value.cast::<U>(), e.kind, e.trainable);
        }
        out
    }
}

/// Forward-pass context: the store, train/eval mode, and the BN batch statistics produced in training.
pub struct Ctx<'a, T: Float> {
    /// The parameters.
    pub store: &'a ParamStore<T>,
    /// Training mode (batch statistics in non-frozen BN).
    pub training: bool,
    /// (layer name, batch statistics) of every training-mode batch norm of the pass, in call order: the
    /// running-statistics updates that [`layers::apply_running_stats`] writes after the step.
    pub bn_stats: RefCell<Vec<(String, crate::kernels::norm::BatchStats)>>,
    /// The training step this pass belongs to (0-based), for schedules inside the model such as the opacity
    /// gate's warm-up; `None` outside the training loop (evaluation, traces), where they count as finished.
    pub step: Option<u64>,
    /// The pass's random draws, recorded (traces) or replayed from a recording; `None`: drawn and forgotten.
    pub draws: Option<Draws>,
}

/// One named random draw of a pass: name, shape, values (docs/trace-format.md, "Names, in order").
pub type Draw = (String, Vec<usize>, Vec<f64>);

/// The random draws of a forward pass (the NeRF rays, the jittered depths, DIS's uniforms), recorded in order
/// or replayed by name, so that another implementation, or this one, can rerun the pass without our RNG.
#[derive(Debug, Default)]
pub struct Draws {
    /// Replay `values` instead of drawing.
    pub replay: bool,
    /// The draws, in the order the pass made them.
    pub values: RefCell<Vec<Draw>>,
}

impl<'a, T: Float> Ctx<'a, T> {
    /// A context over `store`.
    pub fn new(store: &'a ParamStore<T>, training: bool) -> Self {
        Self {
            store,
            training,
            bn_stats: RefCell::new(Vec::new()),
            step: None,
            draws: None,
        }
    }
    /// The same context recording its random draws.
    pub fn recording_draws(mut self) -> Self {
        self.draws = Some(Draws::default());
        self
    }
    /// The same context replaying `draws` (a recording) instead of drawing.
    pub fn replaying_draws(mut self, draws: Vec<Draw>) -> Self {
        self.draws = Some(Draws {
            replay: true,
            values: RefCell::new(draws),
        });
        self
    }
    /// The arrays `names` of one random draw: `live()` (recorded when recording), or the recording's when
    /// replaying. A replay that lacks one of them is a programming error (the recording is of another pass).
    pub fn draw(
        &self,
        names: &[&str],
        live: impl FnOnce() -> Vec<(Vec<usize>, Vec<f64>)>,
    ) -> Vec<Vec<f64>> {
        match &self.draws {
            Some(d) if d.replay => {
                let v = d.values.borrow();
                names
                    .iter()
                    .map(|n| {
                        let found = v.iter().find(|(name, _, _)| name == n);
                        found
                            .unwrap_or_else(|| panic!("the replayed draws have no {n}"))
                            .2
                            .clone()
                    })
                    .collect()
            }
            Some(d) => {
                let drawn = live();
                let mut v = d.values.borrow_mut();
                for (n, (shape, data)) in names.iter().zip(&drawn) {
                    v.push((n.to_string(), shape.clone(), data.clone()));
                }
                drawn.into_iter().map(|(_, data)| data).collect()
            }
            None => live().into_iter().map(|(_, data)| data).collect(),
        }
    }
    /// The same context for training step `step` (0-based).
    pub fn at_step(mut self, step: u64) -> Self {
        self.step = Some(step);
        self
    }
    /// Parameter by name.
    pub fn p(&self, name: &str) -> Tensor<T> {
        self.store.get(name)
    }
}
