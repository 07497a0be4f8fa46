//! Parameters and the `Module` trait through which optimisers, Polyak averaging and file I/O see
//! a network: flat value and gradient slices with a PyTorch `state_dict` name and shape.

use rand::{Rng, RngExt};

use crate::scalar::Scalar;

/// One parameter tensor: its values, the gradient accumulated by backward passes, its PyTorch
/// name (for example `gru.weight_ih_l0`) and shape (`[out, in]` for a weight).
#[derive(Clone, Debug, PartialEq)]
pub struct Param<T> {
    pub name: String,
    pub shape: Vec<usize>,
    pub value: Vec<T>,
    pub grad: Vec<T>,
}

impl<T: Scalar> Param<T> {
    pub fn zeros(name: impl Into<String>, shape: &[usize]) -> Self {
        let len = shape.iter().product();
        Self { name: name.into(), shape: shape.to_vec(), value: vec![T::zero(); len], grad: vec![T::zero(); len] }
    }

    /// U(-bound, bound), PyTorch's default initialisation for Linear and GRU parameters.
    pub fn uniform<R: Rng + ?Sized>(name: impl Into<String>, shape: &[usize], bound: f64, rng: &mut R) -> Self {
        let mut p = Self::zeros(name, shape);
        for v in &mut p.value {
            *v = T::of(rng.random_range(-bound..bound));
        }
        p
    }

    pub fn len(&self) -> usize {
        self.value.len()
    }

    pub fn is_empty(&self) -> bool {
        self.value.is_empty()
    }

    /// Zeroes the gradient (large tensors split over the product threads, [`crate::par`]).
    pub fn zero_grad(&mut self) {
        let len = self.grad.len();
        crate::par::for_rows(&mut self.grad, 1, len, 1, |_, g| g.fill(T::zero()));
    }
}

/// A network seen as its parameters, in a fixed order.
pub trait Module<T: Scalar> {
    fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&'a Param<T>));
    fn visit_params_mut(&mut self, f: &mut dyn FnMut(&mut Param<T>));

    fn zero_grad(&mut self) {
        self.visit_params_mut(&mut |p| p.zero_grad());
    }

    fn num_params(&self) -> usize {
        let mut n = 0;
        self.visit_params(&mut |p| n += p.len());
        n
    }

    /// Names, in visiting order; unique within a network.
    fn param_names(&self) -> Vec<String> {
        let mut names = Vec::new();
        self.visit_params(&mut |p| names.push(p.name.clone()));
        names
    }

    /// All parameter values, concatenated in visiting order.
    fn flat_values(&self) -> Vec<T> {
        let mut out = Vec::with_capacity(self.num_params());
        self.visit_params(&mut |p| out.extend_from_slice(&p.value));
        out
    }

    /// All gradients, concatenated in visiting order.
    fn flat_grads(&self) -> Vec<T> {
        let mut out = Vec::with_capacity(self.num_params());
        self.visit_params(&mut |p| out.extend_from_slice(&p.grad));
        out
    }

    /// Overwrites the values from a flat vector in visiting order.
    fn set_flat_values(&mut self, values: &[T]) {
        assert_eq!(values.len(), self.num_params(), "set_flat_values: wrong length");
        let mut offset = 0;
        self.visit_params_mut(&mut |p| {
            let n = p.len();
            p.value.copy_from_slice(&values[offset..offset + n]);
            offset += n;
        });
    }
}

/// Prefixes a child's parameter names, for composing networks: `prefixed("q1", "0.weight")`.
pub fn prefixed(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// Converts a module's parameters between scalar types (f32 training weights into f64 checks).
pub fn convert_values<A: Scalar, B: Scalar>(from: &dyn Module<A>, to: &mut dyn Module<B>) {
    let values: Vec<B> = from.flat_values().into_iter().map(|x| B::of(x.as_f64())).collect();
    to.set_flat_values(&values);
}
