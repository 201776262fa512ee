//! The generator of `network.rs` (test-only): it builds the three min/max networks of the 7x7
//! median symbolically, simplifies them and prints them as straight-line Rust.
//!
//! Values are SSA nodes (`min`/`max` of two earlier nodes, or an input). Batcher's odd-even
//! merge is built on lists padded to a power of two with `+inf`; `min(x, +inf) = x` and
//! `max(x, +inf) = +inf` make the padding vanish without a single operation, and identical
//! operations are shared (hash-consing). Printing walks back from the wanted outputs only, so
//! every rank nobody reads is pruned: that is how "keep only the ranks that can still become the
//! median" happens without writing it by hand.
//!
//! The test `network_source_is_up_to_date` re-derives the source and compares it with the
//! committed `network.rs` (ignoring layout, so `cargo fmt` may reformat it); run it with
//! `MEDIAN7_REGENERATE=1` to rewrite the file, then rustfmt it.

use std::collections::HashMap;
use std::fmt::Write as _;

/// A value in a network: a node, or one of the two constants that padding introduces.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
enum Val {
    NegInf,
    PosInf,
    Node(usize),
}

/// One SSA node.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
enum Op {
    /// Element `index` of the function argument number `group`.
    Input {
        group: usize,
        index: usize,
    },
    Min(usize, usize),
    Max(usize, usize),
}

/// A network under construction.
#[derive(Default)]
struct Net {
    /// Argument names, in order.
    groups: Vec<&'static str>,
    ops: Vec<Op>,
    memo: HashMap<Op, usize>,
}

impl Net {
    fn node(&mut self, op: Op) -> Val {
        if let Some(&i) = self.memo.get(&op) {
            return Val::Node(i);
        }
        self.ops.push(op);
        self.memo.insert(op, self.ops.len() - 1);
        Val::Node(self.ops.len() - 1)
    }

    /// A new argument `name` holding a sorted list of `len` values.
    fn inputs(&mut self, name: &'static str, len: usize) -> Vec<Val> {
        self.groups.push(name);
        let group = self.groups.len() - 1;
        (0..len)
            .map(|index| self.node(Op::Input { group, index }))
            .collect()
    }

    fn min(&mut self, a: Val, b: Val) -> Val {
        match (a, b) {
            (Val::NegInf, _) | (_, Val::NegInf) => Val::NegInf,
            (Val::PosInf, x) | (x, Val::PosInf) => x,
            (Val::Node(x), Val::Node(y)) if x == y => a,
            (Val::Node(x), Val::Node(y)) => self.node(Op::Min(x.min(y), x.max(y))),
        }
    }

    fn max(&mut self, a: Val, b: Val) -> Val {
        match (a, b) {
            (Val::PosInf, _) | (_, Val::PosInf) => Val::PosInf,
            (Val::NegInf, x) | (x, Val::NegInf) => x,
            (Val::Node(x), Val::Node(y)) if x == y => a,
            (Val::Node(x), Val::Node(y)) => self.node(Op::Max(x.min(y), x.max(y))),
        }
    }

    /// Batcher's odd-even merge of two sorted lists of the same power-of-two length.
    fn odd_even_merge(&mut self, a: &[Val], b: &[Val]) -> Vec<Val> {
        let n = a.len();
        if n == 1 {
            return vec![self.min(a[0], b[0]), self.max(a[0], b[0])];
        }
        let pick = |v: &[Val], from: usize| v.iter().skip(from).step_by(2).copied().collect();
        let (ae, be, ao, bo): (Vec<_>, Vec<_>, Vec<_>, Vec<_>) =
            (pick(a, 0), pick(b, 0), pick(a, 1), pick(b, 1));
        let even = self.odd_even_merge(&ae, &be);
        let odd = self.odd_even_merge(&ao, &bo);
        let mut out = vec![even[0]];
        for i in 0..n - 1 {
            out.push(self.min(odd[i], even[i + 1]));
            out.push(self.max(odd[i], even[i + 1]));
        }
        out.push(odd[n - 1]);
        out
    }

    /// Merges two sorted lists of any lengths (padded with `+inf` to a power of two).
    fn merge(&mut self, a: &[Val], b: &[Val]) -> Vec<Val> {
        let n = a.len().max(b.len()).next_power_of_two();
        let (mut pa, mut pb) = (a.to_vec(), b.to_vec());
        pa.resize(n, Val::PosInf);
        pb.resize(n, Val::PosInf);
        let mut out = self.odd_even_merge(&pa, &pb);
        out.truncate(a.len() + b.len());
        out
    }

    /// Batcher's odd-even merge sort.
    fn sort(&mut self, v: &[Val]) -> Vec<Val> {
        if v.len() <= 1 {
            return v.to_vec();
        }
        let (l, r) = v.split_at(v.len().div_ceil(2));
        let (l, r) = (self.sort(l), self.sort(r));
        self.merge(&l, &r)
    }

    /// The `k`-th smallest (0-based) of the union of two sorted lists: the minimum over all
    /// ways to take `i` values from `a` and `j = k + 1 - i` from `b` of the largest one taken.
    fn kth(&mut self, a: &[Val], b: &[Val], k: usize) -> Val {
        let mut best = Val::PosInf;
        for i in 0..=a.len().min(k + 1) {
            let j = k + 1 - i;
            if j > b.len() {
                continue;
            }
            let from_a = if i == 0 { Val::NegInf } else { a[i - 1] };
            let from_b = if j == 0 { Val::NegInf } else { b[j - 1] };
            let largest = self.max(from_a, from_b);
            best = self.min(best, largest);
        }
        best
    }

    /// Prints a function computing `outs`; `shape` turns the output expressions into the
    /// returned expression. Only the operations `outs` depend on are printed.
    fn emit(
        &self,
        src: &mut String,
        doc: &str,
        signature: &str,
        outs: &[Val],
        shape: fn(&[String]) -> String,
    ) {
        let mut live = vec![false; self.ops.len()];
        let mut stack: Vec<usize> = outs
            .iter()
            .map(|v| match v {
                Val::Node(i) => *i,
                other => panic!("an output of {signature} is the constant {other:?}"),
            })
            .collect();
        while let Some(i) = stack.pop() {
            if !std::mem::replace(&mut live[i], true) {
                if let Op::Min(a, b) | Op::Max(a, b) = self.ops[i] {
                    stack.extend([a, b]);
                }
            }
        }
        let name = |i: usize| match self.ops[i] {
            Op::Input { group, index } => format!("{}[{index}]", self.groups[group]),
            _ => format!("t{i}"),
        };
        let (mut mins, mut maxs) = (0, 0);
        let mut body = String::new();
        for (i, op) in self.ops.iter().enumerate().filter(|(i, _)| live[*i]) {
            let (f, a, b) = match *op {
                Op::Input { .. } => continue,
                Op::Min(a, b) => {
                    mins += 1;
                    ("min", a, b)
                }
                Op::Max(a, b) => {
                    maxs += 1;
                    ("max", a, b)
                }
            };
            writeln!(body, "    let t{i} = {}.{f}({});", name(a), name(b)).unwrap();
        }
        let exprs: Vec<String> = outs
            .iter()
            .map(|v| match v {
                Val::Node(i) => name(*i),
                _ => unreachable!(),
            })
            .collect();
        writeln!(src).unwrap();
        for line in doc.lines() {
            writeln!(src, "/// {line}").unwrap();
        }
        writeln!(src, "///\n/// {mins} min and {maxs} max operations.").unwrap();
        writeln!(src, "#[inline(always)]\n{signature} {{").unwrap();
        src.push_str(&body);
        writeln!(src, "    {}\n}}", shape(&exprs)).unwrap();
    }
}

fn array(e: &[String]) -> String {
    format!("[{}]", e.join(", "))
}

fn pair(e: &[String]) -> String {
    format!("({}, {})", e[0], e[1])
}

/// The source of `network.rs`.
fn network_source() -> String {
    let mut src = String::from(
        "//! Straight-line min/max networks of the exact 7x7 median. @generated by `gen.rs` in this\n\
         //! folder (test `network_source_is_up_to_date`; `MEDIAN7_REGENERATE=1` rewrites it): do not\n\
         //! edit by hand. Every list argument and result is sorted ascending.\n\n\
         use super::MinMax;\n",
    );

    let mut net = Net::default();
    let v = net.inputs("v", 7);
    let sorted = net.sort(&v);
    net.emit(
        &mut src,
        "Sorts one 7-sample column (Batcher's odd-even merge sort, padding pruned).",
        "pub(super) fn sort7<V: MinMax>(v: [V; 7]) -> [V; 7]",
        &sorted,
        array,
    );

    let mut net = Net::default();
    let (a, b) = (net.inputs("a", 7), net.inputs("b", 7));
    let merged = net.merge(&a, &b);
    net.emit(
        &mut src,
        "Merges two sorted columns (Batcher's odd-even merge).",
        "pub(super) fn merge7<V: MinMax>(a: &[V; 7], b: &[V; 7]) -> [V; 14]",
        &merged,
        array,
    );

    // Two neighbouring windows, columns 0..=6 and 1..=7, share the six columns 1..=6 (three
    // merged pairs). Rank 24 of a window is rank 24 of (those 42) + (one 7-column); taking
    // i + j = 25 with j <= 7 needs only ranks 17..=24 of the 42, so the 42 are never sorted.
    let mut net = Net::default();
    let c0 = net.inputs("c0", 7);
    let m1 = net.inputs("m1", 14);
    let m3 = net.inputs("m3", 14);
    let m5 = net.inputs("m5", 14);
    let c7 = net.inputs("c7", 7);
    let m13 = net.merge(&m1, &m3);
    let shared = net.merge(&m13, &m5);
    let left = net.kth(&shared, &c0, 24);
    let right = net.kth(&shared, &c7, 24);
    net.emit(
        &mut src,
        "The medians of two neighbouring 7x7 windows: columns `c0, m1, m3, m5` (left) and\n\
         `m1, m3, m5, c7` (right), where `m1`, `m3`, `m5` are merged column pairs.",
        "pub(super) fn median_pair<V: MinMax>(\n    \
         c0: &[V; 7],\n    m1: &[V; 14],\n    m3: &[V; 14],\n    m5: &[V; 14],\n    c7: &[V; 7],\n\
         ) -> (V, V)",
        &[left, right],
        pair,
    );
    src
}

#[test]
fn network_source_is_up_to_date() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/src/demosaic/median/network.rs"
    );
    let fresh = network_source();
    if std::env::var_os("MEDIAN7_REGENERATE").is_some() {
        std::fs::write(path, &fresh).unwrap();
    }
    let committed = std::fs::read_to_string(path).unwrap_or_default();
    assert!(
        normalized(&committed) == normalized(&fresh),
        "network.rs differs from what gen.rs derives; rerun with MEDIAN7_REGENERATE=1 \
         (then rustfmt the file)"
    );
}

/// The text without whitespace and trailing commas, so that rustfmt's layout does not matter.
fn normalized(src: &str) -> String {
    let compact: String = src.chars().filter(|c| !c.is_whitespace()).collect();
    compact
        .replace(",]", "]")
        .replace(",)", ")")
        .replace(",}", "}")
}

#[test]
fn kth_of_two_lists_matches_sorting_on_numbers() {
    // The k-th formula is the core of the pruning: check it numerically, not only through the
    // 0-1 tests, on lists with ties. Evaluate a network on concrete values.
    fn eval(net: &Net, inputs: &[Vec<u32>], v: Val) -> u32 {
        match v {
            Val::NegInf => 0,
            Val::PosInf => u32::MAX,
            Val::Node(i) => match net.ops[i] {
                Op::Input { group, index } => inputs[group][index],
                Op::Min(a, b) => {
                    eval(net, inputs, Val::Node(a)).min(eval(net, inputs, Val::Node(b)))
                }
                Op::Max(a, b) => {
                    eval(net, inputs, Val::Node(a)).max(eval(net, inputs, Val::Node(b)))
                }
            },
        }
    }
    let mut net = Net::default();
    let a = net.inputs("a", 5);
    let b = net.inputs("b", 3);
    let picks: Vec<Val> = (0..8).map(|k| net.kth(&a, &b, k)).collect();
    let lists = vec![vec![1, 3, 3, 7, 9], vec![2, 3, 8]];
    let mut all: Vec<u32> = lists.concat();
    all.sort_unstable();
    for (k, &p) in picks.iter().enumerate() {
        assert_eq!(eval(&net, &lists, p), all[k], "rank {k}");
    }
}
