//! A TensorFlow Lite loader of our own for the two face models, on tract's operators.
//!
//! The models are read through the flatbuffer schema that `tract-tflite` exports
//! ([`tract_tflite::tflite`]), and each operator is wired into a tract [`TypedModel`] with
//! tract-core's public operators. Only what MediaPipe's short-range face detector and its
//! 468-point face landmark model use is supported: `CONV_2D`, `DEPTHWISE_CONV_2D` (a grouped
//! convolution), `ADD`, `PAD`, `MAX_POOL_2D`, `RESHAPE`, `CONCATENATION`, `RELU`, `PRELU`
//! (`max(x, 0) + α·min(x, 0)`), and `DEQUANTIZE` of fp16 constants (a cast to f32 at load time).
//! Anything else is refused by name, so a model that needs more fails at load, never at run.
//!
//! Tensors are NHWC f32, as TFLite's.

use std::collections::HashMap;
use std::sync::Arc;

use tract_core::internal::*;
use tract_core::ops::array::{Pad, PadMode, TypedConcat};
use tract_core::ops::change_axes::wire_with_rank_broadcast;
use tract_core::ops::cnn::{Conv, KernelFormat, MaxPool, PaddingSpec, PoolSpec};
use tract_core::ops::math;
use tract_core::ops::nn::DataFormat;
use tract_tflite::tflite;

/// Why a model could not be loaded or run.
#[derive(Debug, thiserror::Error)]
pub enum NetworkError {
    /// The bytes are not a TFLite flatbuffer.
    #[error("not a TFLite model: {0}")]
    Format(String),
    /// The model uses an operator or a form of one that this loader does not support.
    #[error("unsupported TFLite operator {op}: {why}")]
    Unsupported {
        /// The operator's TFLite name.
        op: String,
        /// What about it is unsupported.
        why: String,
    },
    /// tract refused to build, optimise or run the graph.
    #[error("inference: {0}")]
    Tract(String),
}

fn tract_err(e: impl std::fmt::Display) -> NetworkError {
    NetworkError::Tract(format!("{e:#}"))
}

/// One loaded, optimised model: a plan built once and shared; each [`Network::run`] makes its
/// own run state, so one `Network` serves many threads.
#[derive(Debug, Clone)]
pub struct Network {
    plan: Arc<TypedSimplePlan>,
    input_shape: Vec<usize>,
}

impl Network {
    /// Loads a TFLite model (one subgraph, one f32 input) and optimises it for this CPU.
    ///
    /// # Errors
    /// [`NetworkError`] when the bytes are not a model or it uses an unsupported operator.
    pub(crate) fn from_tflite(bytes: &[u8]) -> Result<Network, NetworkError> {
        let model =
            tflite::root_as_model(bytes).map_err(|e| NetworkError::Format(e.to_string()))?;
        let (typed, input_shape) = Loader::new(model)?.load()?;
        let plan = typed
            .into_optimized()
            .map_err(tract_err)?
            .into_runnable()
            .map_err(tract_err)?;
        Ok(Network { plan, input_shape })
    }

    /// Runs the model on one NHWC f32 input of [`Network::input_shape`]; each output comes back
    /// flattened in row-major order.
    ///
    /// # Errors
    /// [`NetworkError::Tract`] when the input has the wrong length or inference fails.
    pub fn run(&self, input: Vec<f32>) -> Result<Vec<Vec<f32>>, NetworkError> {
        let tensor = Tensor::from_shape(&self.input_shape, &input).map_err(tract_err)?;
        let outputs = self
            .plan
            .run(tvec!(tensor.into_tvalue()))
            .map_err(tract_err)?;
        outputs
            .iter()
            .map(|t| {
                t.to_plain_array_view::<f32>()
                    .map(|v| v.iter().copied().collect())
                    .map_err(tract_err)
            })
            .collect()
    }
}

/// The state of one load: the flatbuffer, the graph being built and where each TFLite tensor is.
struct Loader<'m> {
    model: tflite::Model<'m>,
    graph: tflite::SubGraph<'m>,
    target: TypedModel,
    wires: HashMap<i32, OutletId>,
}

/// One operator being translated: its name (for errors), inputs and options.
struct Op<'m> {
    name: String,
    flat: tflite::Operator<'m>,
    inputs: Vec<i32>,
    outputs: Vec<i32>,
}

impl Op<'_> {
    fn unsupported(&self, why: impl Into<String>) -> NetworkError {
        NetworkError::Unsupported {
            op: self.name.clone(),
            why: why.into(),
        }
    }
}

impl<'m> Loader<'m> {
    fn new(model: tflite::Model<'m>) -> Result<Loader<'m>, NetworkError> {
        let subgraphs = model
            .subgraphs()
            .ok_or_else(|| NetworkError::Format("no subgraphs".into()))?;
        if subgraphs.len() != 1 {
            return Err(NetworkError::Format(format!(
                "{} subgraphs, expected one",
                subgraphs.len()
            )));
        }
        Ok(Loader {
            model,
            graph: subgraphs.get(0),
            target: TypedModel::default(),
            wires: HashMap::new(),
        })
    }

    fn load(mut self) -> Result<(TypedModel, Vec<usize>), NetworkError> {
        let inputs: Vec<i32> = self
            .graph
            .inputs()
            .ok_or_else(|| NetworkError::Format("no inputs".into()))?
            .iter()
            .collect();
        let [input] = inputs[..] else {
            return Err(NetworkError::Format(format!(
                "{} inputs, expected one",
                inputs.len()
            )));
        };
        let input_shape = self.shape(input)?;
        let source = self
            .target
            .add_source("input", f32::fact(&input_shape))
            .map_err(tract_err)?;
        self.wires.insert(input, source);
        let codes = self
            .model
            .operator_codes()
            .ok_or_else(|| NetworkError::Format("no operator codes".into()))?;
        let operators = self
            .graph
            .operators()
            .ok_or_else(|| NetworkError::Format("no operators".into()))?;
        for (k, flat) in operators.iter().enumerate() {
            let code = codes
                .iter()
                .nth(flat.opcode_index() as usize)
                .ok_or_else(|| NetworkError::Format(format!("operator {k}: bad opcode index")))?;
            let builtin = code.builtin_code().max(tflite::BuiltinOperator(i32::from(
                code.deprecated_builtin_code(),
            )));
            let op = Op {
                name: builtin.variant_name().unwrap_or("CUSTOM").to_string(),
                flat,
                inputs: flat
                    .inputs()
                    .map(|v| v.iter().collect())
                    .unwrap_or_default(),
                outputs: flat
                    .outputs()
                    .map(|v| v.iter().collect())
                    .unwrap_or_default(),
            };
            let wires = self.translate(builtin, &op)?;
            if wires.len() != op.outputs.len() {
                return Err(op.unsupported("output count"));
            }
            for (t, w) in op.outputs.iter().zip(wires) {
                self.wires.insert(*t, w);
            }
        }
        let outputs =
            self.graph
                .outputs()
                .ok_or_else(|| NetworkError::Format("no outputs".into()))?
                .iter()
                .map(|t| {
                    self.wires.get(&t).copied().ok_or_else(|| {
                        NetworkError::Format(format!("output tensor {t} is never made"))
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
        self.target
            .select_output_outlets(&outputs)
            .map_err(tract_err)?;
        Ok((self.target, input_shape))
    }

    fn tensor(&self, id: i32) -> Result<tflite::Tensor<'m>, NetworkError> {
        let tensors = self
            .graph
            .tensors()
            .ok_or_else(|| NetworkError::Format("no tensors".into()))?;
        usize::try_from(id)
            .ok()
            .filter(|i| *i < tensors.len())
            .map(|i| tensors.get(i))
            .ok_or_else(|| NetworkError::Format(format!("tensor {id} out of range")))
    }

    fn shape(&self, id: i32) -> Result<Vec<usize>, NetworkError> {
        let t = self.tensor(id)?;
        t.shape()
            .map(|s| s.iter().collect::<Vec<i32>>())
            .unwrap_or_default()
            .into_iter()
            .map(|d| {
                usize::try_from(d)
                    .map_err(|_| NetworkError::Format(format!("tensor {id}: dimension {d}")))
            })
            .collect()
    }

    /// The raw bytes of a constant tensor, or `None` for a computed one.
    fn constant_bytes(&self, id: i32) -> Result<Option<&'m [u8]>, NetworkError> {
        let t = self.tensor(id)?;
        let buffers = self
            .model
            .buffers()
            .ok_or_else(|| NetworkError::Format("no buffers".into()))?;
        let b = t.buffer() as usize;
        if b == 0 || b >= buffers.len() {
            return Ok(None);
        }
        Ok(buffers
            .get(b)
            .data()
            .map(|d| d.bytes())
            .filter(|d| !d.is_empty()))
    }

    /// A constant tensor as f32 (from f32 or f16 data) or i32.
    fn constant(&self, id: i32) -> Result<Option<Tensor>, NetworkError> {
        let Some(bytes) = self.constant_bytes(id)? else {
            return Ok(None);
        };
        let shape = self.shape(id)?;
        let len: usize = shape.iter().product();
        let kind = self.tensor(id)?.type_();
        let bad =
            || NetworkError::Format(format!("tensor {id}: {} bytes for {shape:?}", bytes.len()));
        let tensor = match kind {
            tflite::TensorType::FLOAT32 => {
                let v = words::<4>(bytes, len).ok_or_else(bad)?;
                let v: Vec<f32> = v.into_iter().map(f32::from_le_bytes).collect();
                Tensor::from_shape(&shape, &v)
            }
            tflite::TensorType::FLOAT16 => {
                let v = words::<2>(bytes, len).ok_or_else(bad)?;
                let v: Vec<f32> = v
                    .into_iter()
                    .map(|w| f16::from_bits(u16::from_le_bytes(w)).to_f32())
                    .collect();
                Tensor::from_shape(&shape, &v)
            }
            tflite::TensorType::INT32 => {
                let v = words::<4>(bytes, len).ok_or_else(bad)?;
                let v: Vec<i32> = v.into_iter().map(i32::from_le_bytes).collect();
                Tensor::from_shape(&shape, &v)
            }
            other => {
                return Err(NetworkError::Format(format!(
                    "tensor {id}: constant of type {:?}",
                    other.variant_name()
                )));
            }
        };
        tensor.map(Some).map_err(tract_err)
    }

    /// The wire of a TFLite tensor: computed earlier, or a constant added now.
    fn wire(&mut self, id: i32) -> Result<OutletId, NetworkError> {
        if let Some(w) = self.wires.get(&id) {
            return Ok(*w);
        }
        let konst = self.constant(id)?.ok_or_else(|| {
            NetworkError::Format(format!("tensor {id} is used before it is made"))
        })?;
        let w = self
            .target
            .add_const(format!("const.{id}"), konst)
            .map_err(tract_err)?;
        self.wires.insert(id, w);
        Ok(w)
    }

    fn input(&mut self, op: &Op, k: usize) -> Result<OutletId, NetworkError> {
        let id = *op
            .inputs
            .get(k)
            .ok_or_else(|| op.unsupported(format!("missing input {k}")))?;
        self.wire(id)
    }

    fn const_input(&self, op: &Op, k: usize) -> Result<Tensor, NetworkError> {
        let id = *op
            .inputs
            .get(k)
            .ok_or_else(|| op.unsupported(format!("missing input {k}")))?;
        self.constant(id)?
            .ok_or_else(|| op.unsupported(format!("input {k} must be a constant")))
    }

    fn node(
        &mut self,
        op: &Op,
        suffix: &str,
        node: impl Into<Box<dyn TypedOp>>,
        inputs: &[OutletId],
    ) -> Result<OutletId, NetworkError> {
        let name = self.target.unique_name(format!("{}.{suffix}", op.name));
        let w = self
            .target
            .wire_node(name, node, inputs)
            .map_err(tract_err)?;
        first_output(op, &w)
    }

    fn broadcast(
        &mut self,
        op: &Op,
        suffix: &str,
        node: impl Into<Box<dyn TypedOp>>,
        inputs: &[OutletId],
    ) -> Result<OutletId, NetworkError> {
        let name = self.target.unique_name(format!("{}.{suffix}", op.name));
        let w =
            wire_with_rank_broadcast(name, &mut self.target, node, inputs).map_err(tract_err)?;
        first_output(op, &w)
    }

    fn scalar(&mut self, v: f32) -> Result<OutletId, NetworkError> {
        let name = self.target.unique_name("scalar");
        self.target.add_const(name, tensor0(v)).map_err(tract_err)
    }

    fn translate(
        &mut self,
        builtin: tflite::BuiltinOperator,
        op: &Op,
    ) -> Result<Vec<OutletId>, NetworkError> {
        use tflite::BuiltinOperator as B;
        let out = match builtin {
            B::DEQUANTIZE => self.dequantize(op)?,
            B::CONV_2D => self.conv(op, false)?,
            B::DEPTHWISE_CONV_2D => self.conv(op, true)?,
            B::ADD => {
                let (a, b) = (self.input(op, 0)?, self.input(op, 1)?);
                let sum = self.broadcast(op, "add", math::add(), &[a, b])?;
                let act = op
                    .flat
                    .builtin_options_as_add_options()
                    .map(|o| o.fused_activation_function())
                    .unwrap_or(tflite::ActivationFunctionType::NONE);
                self.activation(op, sum, act)?
            }
            B::RELU => {
                let x = self.input(op, 0)?;
                self.activation(op, x, tflite::ActivationFunctionType::RELU)?
            }
            B::PRELU => self.prelu(op)?,
            B::PAD => self.pad(op)?,
            B::MAX_POOL_2D => self.max_pool(op)?,
            B::RESHAPE => self.reshape(op)?,
            B::CONCATENATION => self.concat(op)?,
            _ => return Err(op.unsupported("not used by the face models")),
        };
        Ok(vec![out])
    }

    /// fp16 constants become f32 constants: the cast is done once, here.
    fn dequantize(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let t = self.const_input(op, 0)?;
        let name = self.target.unique_name("dequantized");
        self.target.add_const(name, t).map_err(tract_err)
    }

    fn activation(
        &mut self,
        op: &Op,
        x: OutletId,
        act: tflite::ActivationFunctionType,
    ) -> Result<OutletId, NetworkError> {
        use tflite::ActivationFunctionType as A;
        match act {
            A::NONE => Ok(x),
            A::RELU => {
                let zero = self.scalar(0.0)?;
                self.broadcast(op, "relu", math::max(), &[x, zero])
            }
            A::RELU6 => {
                let zero = self.scalar(0.0)?;
                let six = self.scalar(6.0)?;
                let lo = self.broadcast(op, "relu6.lo", math::max(), &[x, zero])?;
                self.broadcast(op, "relu6.hi", math::min(), &[lo, six])
            }
            other => Err(op.unsupported(format!(
                "fused activation {}",
                other.variant_name().unwrap_or("?")
            ))),
        }
    }

    /// `max(x, 0) + α·min(x, 0)`, α broadcast over the trailing (channel) axes.
    fn prelu(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let x = self.input(op, 0)?;
        let alpha = self.input(op, 1)?;
        let zero = self.scalar(0.0)?;
        let pos = self.broadcast(op, "pos", math::max(), &[x, zero])?;
        let neg = self.broadcast(op, "neg", math::min(), &[x, zero])?;
        let scaled = self.broadcast(op, "alpha", math::mul(), &[neg, alpha])?;
        self.broadcast(op, "prelu", math::add(), &[pos, scaled])
    }

    fn padding(op: &Op, p: tflite::Padding) -> Result<PaddingSpec, NetworkError> {
        match p {
            tflite::Padding::SAME => Ok(PaddingSpec::SameUpper),
            tflite::Padding::VALID => Ok(PaddingSpec::Valid),
            other => Err(op.unsupported(format!("padding {other:?}"))),
        }
    }

    fn conv(&mut self, op: &Op, depthwise: bool) -> Result<OutletId, NetworkError> {
        let x = self.input(op, 0)?;
        let kernel = self.input(op, 1)?;
        let bias = self.input(op, 2)?;
        let kshape = self
            .target
            .outlet_fact(kernel)
            .map_err(tract_err)?
            .shape
            .clone();
        let kshape: Vec<usize> = kshape
            .as_concrete()
            .ok_or_else(|| op.unsupported("symbolic kernel"))?
            .to_vec();
        let [o, kh, kw, i] = kshape[..] else {
            return Err(op.unsupported(format!("kernel of shape {kshape:?}")));
        };
        let (padding, strides, dilations, act, group, channels) = if depthwise {
            let opts = op
                .flat
                .builtin_options_as_depthwise_conv_2_doptions()
                .ok_or_else(|| op.unsupported("options"))?;
            if o != 1 || opts.depth_multiplier() != 1 {
                return Err(op.unsupported("depth multiplier other than 1"));
            }
            (
                Self::padding(op, opts.padding())?,
                [opts.stride_h(), opts.stride_w()],
                [opts.dilation_h_factor(), opts.dilation_w_factor()],
                opts.fused_activation_function(),
                i,
                (i, i),
            )
        } else {
            let opts = op
                .flat
                .builtin_options_as_conv_2_doptions()
                .ok_or_else(|| op.unsupported("options"))?;
            (
                Self::padding(op, opts.padding())?,
                [opts.stride_h(), opts.stride_w()],
                [opts.dilation_h_factor(), opts.dilation_w_factor()],
                opts.fused_activation_function(),
                1,
                (i, o),
            )
        };
        let positive = |v: [i32; 2]| -> Result<TVec<usize>, NetworkError> {
            v.iter()
                .map(|&s| {
                    usize::try_from(s)
                        .ok()
                        .filter(|s| *s > 0)
                        .ok_or_else(|| op.unsupported(format!("stride or dilation {s}")))
                })
                .collect()
        };
        let pool_spec = PoolSpec {
            data_format: DataFormat::NHWC,
            kernel_shape: tvec!(kh, kw),
            padding,
            strides: Some(positive(strides)?),
            dilations: Some(positive(dilations)?),
            input_channels: channels.0,
            output_channels: channels.1,
        };
        let conv = Conv {
            pool_spec,
            kernel_fmt: KernelFormat::OHWI,
            group,
            q_params: None,
        };
        let y = self.node(op, "conv", conv, &[x, kernel, bias])?;
        self.activation(op, y, act)
    }

    fn pad(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let x = self.input(op, 0)?;
        let pads = self.const_input(op, 1)?;
        let pads: Vec<i32> = pads
            .to_plain_array_view::<i32>()
            .map_err(tract_err)?
            .iter()
            .copied()
            .collect();
        let pads = pads
            .chunks_exact(2)
            .map(|p| match (usize::try_from(p[0]), usize::try_from(p[1])) {
                (Ok(a), Ok(b)) => Ok((a, b)),
                _ => Err(op.unsupported("negative padding")),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mode = PadMode::Constant(tensor0(0f32).into_arc_tensor());
        self.node(op, "pad", Pad { pads, mode }, &[x])
    }

    fn max_pool(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let x = self.input(op, 0)?;
        let opts = op
            .flat
            .builtin_options_as_pool_2_doptions()
            .ok_or_else(|| op.unsupported("options"))?;
        let shape = self.target.outlet_fact(x).map_err(tract_err)?.shape.clone();
        let channels = shape
            .as_concrete()
            .and_then(|s| s.last().copied())
            .ok_or_else(|| op.unsupported("symbolic input"))?;
        let dims = [
            opts.stride_h(),
            opts.stride_w(),
            opts.filter_height(),
            opts.filter_width(),
        ]
        .map(|d| usize::try_from(d).ok().filter(|d| *d > 0));
        let [Some(sh), Some(sw), Some(fh), Some(fw)] = dims else {
            return Err(op.unsupported("stride or filter size"));
        };
        let pool_spec = PoolSpec {
            data_format: DataFormat::NHWC,
            kernel_shape: tvec!(fh, fw),
            padding: Self::padding(op, opts.padding())?,
            strides: Some(tvec!(sh, sw)),
            dilations: None,
            input_channels: channels,
            output_channels: channels,
        };
        let pool = MaxPool {
            pool_spec,
            with_index_outputs: None,
        };
        let y = self.node(op, "maxpool", pool, &[x])?;
        self.activation(op, y, opts.fused_activation_function())
    }

    fn reshape(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let x = self.input(op, 0)?;
        let from: TVec<TDim> = self
            .target
            .outlet_fact(x)
            .map_err(tract_err)?
            .shape
            .to_tvec();
        // the output tensor's declared shape is the target: it is concrete in these models
        let out = *op
            .outputs
            .first()
            .ok_or_else(|| op.unsupported("no output"))?;
        let to: TVec<TDim> = self.shape(out)?.into_iter().map(TDim::from).collect();
        let (a, b): (i64, i64) = (
            from.iter().map(|d| d.to_i64().unwrap_or(-1)).product(),
            to.iter().map(|d| d.to_i64().unwrap_or(-1)).product(),
        );
        if a != b || a < 0 {
            return Err(op.unsupported(format!("reshape {from:?} to {to:?}")));
        }
        self.node(op, "reshape", AxisOp::Reshape(0, from, to), &[x])
    }

    fn concat(&mut self, op: &Op) -> Result<OutletId, NetworkError> {
        let opts = op
            .flat
            .builtin_options_as_concatenation_options()
            .ok_or_else(|| op.unsupported("options"))?;
        let inputs = (0..op.inputs.len())
            .map(|k| self.input(op, k))
            .collect::<Result<Vec<_>, _>>()?;
        let rank = self
            .target
            .outlet_fact(*inputs.first().ok_or_else(|| op.unsupported("no inputs"))?)
            .map_err(tract_err)?
            .rank() as i32;
        let axis = opts.axis();
        let axis = if axis < 0 { axis + rank } else { axis };
        let axis = usize::try_from(axis).map_err(|_| op.unsupported("axis"))?;
        let y = self.node(op, "concat", TypedConcat { axis }, &inputs)?;
        self.activation(op, y, opts.fused_activation_function())
    }
}

/// The one output of a wired node.
fn first_output(op: &Op, wires: &[OutletId]) -> Result<OutletId, NetworkError> {
    wires
        .first()
        .copied()
        .ok_or_else(|| op.unsupported("no output"))
}

/// `len` little-endian words of `N` bytes, or `None` when the buffer has another size.
fn words<const N: usize>(bytes: &[u8], len: usize) -> Option<Vec<[u8; N]>> {
    if bytes.len() != len.checked_mul(N)? {
        return None;
    }
    Some(
        bytes
            .chunks_exact(N)
            .map(|c| {
                let mut w = [0u8; N];
                w.copy_from_slice(c);
                w
            })
            .collect(),
    )
}
