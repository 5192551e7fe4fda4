//! The server's kernels as ONNX Runtime custom operators, declared one way: each has a [`Signature`] (the node type
//! [`super::graph_rewrite`] writes, its input and output types) and makes one node's compute function when the
//! session is created, reading and checking the node's attributes there, once; [`Registered`] is the `Operator`
//! ONNX Runtime sees, and puts the operator's name in front of every error it answers.

use ort::operator::{BoxedKernel, ComputeContext, KernelContext, Operator, OperatorInput, OperatorOutput};
use ort::value::{TensorElementType, ValueRef, ValueRefMut};

/// An operator's node type in the rewritten graphs and its inputs' and outputs' element types, all required.
#[derive(Debug, Clone, Copy)]
pub struct Signature {
    pub name: &'static str,
    pub inputs: &'static [TensorElementType],
    pub outputs: &'static [TensorElementType],
}

/// One of the server's kernels.
pub trait CustomOp: Send + Sync + 'static {
    fn signature(&self) -> Signature;
    /// One node's compute, its attributes read from `attributes` and checked here: a node without one it needs
    /// fails the session's creation, not each run.
    fn kernel(&self, attributes: &KernelContext<'_>) -> Result<Compute, String>;
}

/// One node's compute: reads its inputs from the context and writes its outputs.
pub type Compute = Box<dyn FnMut(&ComputeContext) -> ort::Result<()> + Send>;

/// A kernel's error, named by [`Registered`].
pub fn fail(message: impl Into<String>) -> ort::Error {
    ort::Error::new(message.into())
}

/// The node's input `i`, which it must have.
pub fn input<'c>(ctx: &'c ComputeContext, i: usize) -> ort::Result<ValueRef<'c>> {
    ctx.input(i)?.ok_or_else(|| fail(format!("no input {i}")))
}

/// The node's output `i`, of `shape`.
pub fn output<'c>(ctx: &'c ComputeContext, i: usize, shape: Vec<i64>) -> ort::Result<ValueRefMut<'c>> {
    ctx.output(i, shape)?.ok_or_else(|| fail(format!("no output {i}")))
}

/// An integer attribute the node must have.
pub fn required_i64(attributes: &KernelContext<'_>, name: &str) -> Result<i64, String> {
    attributes.get::<i64>(name).ok_or_else(|| format!("no `{name}` attribute"))
}

/// A [`CustomOp`] as ONNX Runtime registers it.
pub struct Registered<T>(pub T);

impl<T: CustomOp> Operator for Registered<T> {
    type Kernel<'attr> = BoxedKernel<'attr>;

    fn name(&self) -> &str {
        self.0.signature().name
    }

    fn inputs(&self) -> impl IntoIterator<Item = OperatorInput> {
        self.0.signature().inputs.iter().map(|&t| OperatorInput::required(t))
    }

    fn outputs(&self) -> impl IntoIterator<Item = OperatorOutput> {
        self.0.signature().outputs.iter().map(|&t| OperatorOutput::required(t))
    }

    fn create_kernel<'attr>(&self, attributes: &KernelContext<'attr>) -> ort::Result<Self::Kernel<'attr>> {
        let name = self.0.signature().name;
        let mut compute = self.0.kernel(attributes).map_err(|m| ort::Error::new(format!("{name}: {m}")))?;
        Ok(Box::new(move |ctx: &ComputeContext| compute(ctx).map_err(|e| ort::Error::new(format!("{name}: {e}")))))
    }
}
