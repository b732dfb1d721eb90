//! A small builder of ONNX graphs over ONNX's own protobuf types (`onnx.proto`, compiled by
//! prost): initializers named after the reference's parameters, nodes with generated output
//! names, and the few composite patterns the networks need (Mish, GroupNorm, Linear).
//!
//! Every composite is written with operators that every runtime has had since opset 13, so the
//! same file runs in onnxruntime, TensorRT and tract:
//! - Mish(x) = x · tanh(softplus(x)) as `Softplus → Tanh → Mul` (opset 18's `Mish` is newer);
//! - GroupNorm(G) over (B, C, T) as `Reshape (B, G, C/G·T) → InstanceNormalization (γ = 1,
//!   β = 0, ε) → Reshape (B, C, T) → Mul γ → Add β`, which is the same normalization (each group
//!   of each item over its channels and time, biased variance) without opset 18's
//!   `GroupNormalization`, whose per-group scale changed meaning in opset 21;
//! - Linear(x) = x Wᵀ + b as `Gemm` with `transB = 1` and PyTorch's (out, in) weight, or for
//!   tokens (B, T, in) as `MatMul(x, Transpose(W)) → Add b`;
//! - LayerNorm over the last axis as `ReduceMean → Sub → Mul → ReduceMean → Add ε → Sqrt → Div →
//!   Mul γ → Add β` (opset 17's `LayerNormalization` is newer than tract's and older TensorRTs'
//!   readers), the biased variance as PyTorch;
//! - the exact GELU, 0.5·x·(1 + erf(x/√2)), with `Erf`;
//! - Diffusion Policy's `SinusoidalPosEmb`: [sin(t·fᵢ) ‖ cos(t·fᵢ)] with fᵢ = exp(−i·ln(10⁴)/(h − 1)),
//!   h = d/2, the frequencies computed in f32 as PyTorch does.
use crate::proto::{
    attribute_proto::AttributeType, tensor_proto::DataType, tensor_shape_proto, type_proto, AttributeProto, GraphProto, NodeProto,
    TensorProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

/// One dimension of a graph input or output: fixed, or named and free (the batch, the horizon).
#[derive(Debug, Clone)]
pub enum Dim {
    Fixed(usize),
    Named(&'static str),
}

/// A graph under construction.
#[derive(Debug, Default)]
pub struct Graph {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    next: usize,
}

/// An attribute of a node.
pub enum Attr {
    Int(&'static str, i64),
    Ints(&'static str, Vec<i64>),
    Float(&'static str, f32),
}

impl Attr {
    fn proto(self) -> AttributeProto {
        let mut a = AttributeProto::default();
        match self {
            Attr::Int(n, v) => {
                a.name = Some(n.into());
                a.r#type = Some(AttributeType::Int as i32);
                a.i = Some(v);
            }
            Attr::Ints(n, v) => {
                a.name = Some(n.into());
                a.r#type = Some(AttributeType::Ints as i32);
                a.ints = v;
            }
            Attr::Float(n, v) => {
                a.name = Some(n.into());
                a.r#type = Some(AttributeType::Float as i32);
                a.f = Some(v);
            }
        }
        a
    }
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Fixed(n) => tensor_shape_proto::dimension::Value::DimValue(*n as i64),
                Dim::Named(s) => tensor_shape_proto::dimension::Value::DimParam((*s).into()),
            }),
            denotation: None,
        })
        .collect();
    let tensor = type_proto::Tensor { elem_type: Some(DataType::Float as i32), shape: Some(TensorShapeProto { dim }) };
    ValueInfoProto { name: Some(name.into()), r#type: Some(TypeProto { value: Some(type_proto::Value::TensorType(tensor)), denotation: None }), ..Default::default() }
}

impl Graph {
    /// Declares an f32 graph input.
    pub fn input(&mut self, name: &str, dims: &[Dim]) -> String {
        self.inputs.push(value_info(name, dims));
        name.to_string()
    }

    /// Declares `value` as the f32 graph output `name` (through an Identity, so the name is the user's).
    pub fn output(&mut self, value: &str, name: &str, dims: &[Dim]) {
        self.nodes.push(NodeProto { input: vec![value.into()], output: vec![name.into()], op_type: Some("Identity".into()), ..Default::default() });
        self.outputs.push(value_info(name, dims));
    }

    /// An f32 initializer (little-endian raw data), named as given.
    pub fn weight(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            name: Some(name.into()),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: Some(DataType::Float as i32),
            raw_data: Some(raw),
            ..Default::default()
        });
        name.to_string()
    }

    /// An int64 constant (shapes, axes, split sizes), given a fresh name.
    pub fn ints(&mut self, hint: &str, data: &[i64]) -> String {
        let name = self.fresh(hint);
        self.initializers.push(TensorProto {
            name: Some(name.clone()),
            dims: vec![data.len() as i64],
            data_type: Some(DataType::Int64 as i32),
            int64_data: data.to_vec(),
            ..Default::default()
        });
        name
    }

    fn fresh(&mut self, hint: &str) -> String {
        self.next += 1;
        format!("{hint}_{}", self.next)
    }

    /// A node with one output; returns the output's name (`hint` names the node and its output).
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>, hint: &str) -> String {
        let out = self.fresh(hint);
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: Some(out.clone()),
            op_type: Some(op.into()),
            attribute: attrs.into_iter().map(Attr::proto).collect(),
            ..Default::default()
        });
        out
    }

    /// A node with several outputs (Split).
    pub fn op_n(&mut self, op: &str, inputs: &[&str], attrs: Vec<Attr>, hint: &str, n: usize) -> Vec<String> {
        let outs: Vec<String> = (0..n).map(|_| self.fresh(hint)).collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outs.clone(),
            name: Some(format!("{hint}_node_{}", self.next)),
            op_type: Some(op.into()),
            attribute: attrs.into_iter().map(Attr::proto).collect(),
            ..Default::default()
        });
        outs
    }

    /// Mish(x) = x·tanh(softplus(x)).
    pub fn mish(&mut self, x: &str, hint: &str) -> String {
        let sp = self.op("Softplus", &[x], vec![], &format!("{hint}/softplus"));
        let th = self.op("Tanh", &[&sp], vec![], &format!("{hint}/tanh"));
        self.op("Mul", &[x, &th], vec![], &format!("{hint}/mish"))
    }

    /// x Wᵀ + b for x (B, in) and PyTorch's `weight` (out, in), `bias` (out,).
    pub fn linear(&mut self, x: &str, weight: &str, bias: &str, hint: &str) -> String {
        self.op("Gemm", &[x, weight, bias], vec![Attr::Int("transB", 1)], hint)
    }

    /// x Wᵀ + b over the last axis of x (…, in), for PyTorch's `weight` (out, in) and `bias` (out,).
    pub fn linear_tokens(&mut self, x: &str, weight: &str, bias: &str, hint: &str) -> String {
        let wt = self.op("Transpose", &[weight], vec![Attr::Ints("perm", vec![1, 0])], &format!("{hint}/weight_t"));
        let y = self.op("MatMul", &[x, &wt], vec![], &format!("{hint}/matmul"));
        self.op("Add", &[&y, bias], vec![], hint)
    }

    /// LayerNorm over the last axis, ε = 1e-5, affine `gamma`/`beta` (C,).
    pub fn layer_norm(&mut self, x: &str, gamma: &str, beta: &str, hint: &str) -> String {
        let mean = |g: &mut Self, v: &str, h: &str| g.op("ReduceMean", &[v], vec![Attr::Ints("axes", vec![-1]), Attr::Int("keepdims", 1)], h);
        let mu = mean(self, x, &format!("{hint}/mean"));
        let centred = self.op("Sub", &[x, &mu], vec![], &format!("{hint}/centre"));
        let sq = self.op("Mul", &[&centred, &centred], vec![], &format!("{hint}/square"));
        let var = mean(self, &sq, &format!("{hint}/var"));
        let eps = self.weight(&format!("{hint}/epsilon"), &[], &[1e-5]);
        let ve = self.op("Add", &[&var, &eps], vec![], &format!("{hint}/var_eps"));
        let sd = self.op("Sqrt", &[&ve], vec![], &format!("{hint}/std"));
        let n = self.op("Div", &[&centred, &sd], vec![], &format!("{hint}/normalize"));
        let scaled = self.op("Mul", &[&n, gamma], vec![], &format!("{hint}/gamma"));
        self.op("Add", &[&scaled, beta], vec![], &format!("{hint}/beta"))
    }

    /// The exact (erf) GELU.
    pub fn gelu(&mut self, x: &str, hint: &str) -> String {
        let inv_sqrt2 = self.weight(&format!("{hint}/inv_sqrt2"), &[], &[std::f32::consts::FRAC_1_SQRT_2]);
        let one = self.weight(&format!("{hint}/one"), &[], &[1.0]);
        let half = self.weight(&format!("{hint}/half"), &[], &[0.5]);
        let s = self.op("Mul", &[x, &inv_sqrt2], vec![], &format!("{hint}/scaled"));
        let e = self.op("Erf", &[&s], vec![], &format!("{hint}/erf"));
        let e1 = self.op("Add", &[&e, &one], vec![], &format!("{hint}/erf1"));
        let xh = self.op("Mul", &[x, &half], vec![], &format!("{hint}/half_x"));
        self.op("Mul", &[&xh, &e1], vec![], &format!("{hint}/gelu"))
    }

    /// `SinusoidalPosEmb` of width `dim` on t (B,) → (B, dim); the frequencies are written once
    /// per graph and width under `freqs_name`.
    pub fn sinusoidal_embedding(&mut self, t: &str, dim: usize, freqs_name: &str, hint: &str) -> String {
        let half = dim / 2;
        if !self.initializers.iter().any(|i| i.name.as_deref() == Some(freqs_name)) {
            let scale = (10000f64).ln() / (half.max(2) - 1) as f64;
            let freqs: Vec<f32> = (0..half).map(|i| (i as f32 * (-scale) as f32).exp()).collect();
            self.weight(freqs_name, &[1, half], &freqs);
        }
        let axis1 = self.ints("axis1", &[1]);
        let t1 = self.op("Unsqueeze", &[t, &axis1], vec![], &format!("{hint}/t"));
        let arg = self.op("Mul", &[&t1, freqs_name], vec![], &format!("{hint}/arg"));
        let s = self.op("Sin", &[&arg], vec![], &format!("{hint}/sin"));
        let c = self.op("Cos", &[&arg], vec![], &format!("{hint}/cos"));
        self.op("Concat", &[&s, &c], vec![Attr::Int("axis", 1)], &format!("{hint}/emb"))
    }

    /// GroupNorm with `groups` groups over (B, C, T), ε = 1e-5, affine `gamma`/`beta` given as
    /// (C, 1) initializers.
    pub fn group_norm(&mut self, x: &str, groups: usize, gamma: &str, beta: &str, hint: &str) -> String {
        let grouped = self.ints(&format!("{hint}/grouped_shape"), &[0, groups as i64, -1]);
        let r = self.op("Reshape", &[x, &grouped], vec![], &format!("{hint}/group"));
        let ones = self.weight(&format!("{hint}/unit_scale"), &[groups], &vec![1.0; groups]);
        let zeros = self.weight(&format!("{hint}/zero_bias"), &[groups], &vec![0.0; groups]);
        let n = self.op("InstanceNormalization", &[&r, &ones, &zeros], vec![Attr::Float("epsilon", 1e-5)], &format!("{hint}/normalize"));
        let shape = self.op("Shape", &[x], vec![], &format!("{hint}/shape"));
        let back = self.op("Reshape", &[&n, &shape], vec![], &format!("{hint}/ungroup"));
        let scaled = self.op("Mul", &[&back, gamma], vec![], &format!("{hint}/gamma"));
        self.op("Add", &[&scaled, beta], vec![], &format!("{hint}/beta"))
    }

    /// The finished graph.
    pub fn finish(self, name: &str) -> GraphProto {
        GraphProto {
            node: self.nodes,
            name: Some(name.into()),
            initializer: self.initializers,
            input: self.inputs,
            output: self.outputs,
            ..Default::default()
        }
    }
}
