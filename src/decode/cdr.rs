//! ROS 2 messages, as rosbag2 writes them into MCAP: schema encoding `ros2msg` (the
//! message definition text, the types it uses appended after `====` lines with a
//! `MSG: pkg/Type` header) and message encoding `cdr` (a 4-byte encapsulation header,
//! then the fields in order, little or big endian, each primitive aligned to its own size
//! counted from the end of the header; strings and sequences prefixed by a uint32 count).
//!
//! [`MsgSchema`] parses the text into definitions with every type resolved; a
//! [`Path`] names a field by dotted path; [`MsgSchema::read`] walks a message's bytes
//! only as far as the fields asked for, skipping the rest (a camera frame's pixels are
//! borrowed, not copied). Nothing in outside bytes can make it panic, loop without
//! consuming input or recurse without bound.

use std::collections::HashMap;

/// Nesting deeper than this (sequences of messages inside messages) is refused.
const MAX_DEPTH: usize = 64;

/// A fixed-size array of messages longer than this is skipped element by element (its
/// bytes bound the work) rather than measured once when the schema is parsed.
const MAX_FIXED_ARRAY: usize = 4096;

/// A primitive field type of ROS 2's interface definition language.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    /// `bool`: one byte.
    Bool,
    /// `byte`, `uint8`, `char` (one unsigned byte).
    U8,
    /// `int8`.
    I8,
    /// `int16`.
    I16,
    /// `uint16`.
    U16,
    /// `int32`.
    I32,
    /// `uint32`.
    U32,
    /// `int64`.
    I64,
    /// `uint64`.
    U64,
    /// `float32`.
    F32,
    /// `float64`.
    F64,
    /// `string` (bounded or not): uint32 length with the terminating NUL, then bytes.
    String,
}

impl Prim {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "bool" => Self::Bool,
            "byte" | "uint8" | "char" => Self::U8,
            "int8" => Self::I8,
            "int16" => Self::I16,
            "uint16" => Self::U16,
            "int32" => Self::I32,
            "uint32" => Self::U32,
            "int64" => Self::I64,
            "uint64" => Self::U64,
            "float32" => Self::F32,
            "float64" => Self::F64,
            "string" => Self::String,
            _ => return None,
        })
    }

    /// The type's name in a definition.
    fn name(self) -> &'static str {
        match self {
            Self::Bool => "bool",
            Self::U8 => "uint8",
            Self::I8 => "int8",
            Self::I16 => "int16",
            Self::U16 => "uint16",
            Self::I32 => "int32",
            Self::U32 => "uint32",
            Self::I64 => "int64",
            Self::U64 => "uint64",
            Self::F32 => "float32",
            Self::F64 => "float64",
            Self::String => "string",
        }
    }

    /// Bytes on the wire, and the alignment (a string: its length prefix).
    fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 | Self::I8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 | Self::String => 4,
            Self::I64 | Self::U64 | Self::F64 => 8,
        }
    }
}

/// A field's element type: a primitive, or a message definition of the schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Base {
    Prim(Prim),
    Msg(usize),
}

/// One value, a fixed-size array, or a sequence (bounded or not: the same on the wire).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Arity {
    One,
    Array(usize),
    Sequence,
}

#[derive(Debug, Clone)]
struct Field {
    name: String,
    base: Base,
    arity: Arity,
}

#[derive(Debug, Clone)]
struct Def {
    /// `pkg/Type`.
    name: String,
    fields: Vec<Field>,
}

/// A parsed `ros2msg` schema: the root message and every type it uses.
#[derive(Debug, Clone)]
pub struct MsgSchema {
    /// Definitions; the root is the first.
    defs: Vec<Def>,
    /// For each definition without strings or sequences (its size on the wire depends
    /// only on where it starts, modulo 8): the bytes one value takes, by start offset
    /// modulo 8. Skipping such a message is one step, not a walk over its fields.
    fixed: Vec<Option<[usize; 8]>>,
}

/// A field of the root message by path: the field's index at each level.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Path(Vec<usize>);

/// What a field holds, as read from a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Value<'a> {
    /// A number or bool (as 0 / 1).
    Number(f64),
    /// A string's bytes, without the terminating NUL.
    Text(&'a [u8]),
    /// An array or sequence of bytes (`uint8`, `byte`, `char`, `int8`), borrowed.
    Bytes(&'a [u8]),
    /// An array or sequence of other numbers.
    Numbers(Vec<f64>),
    /// Anything else (messages, arrays of strings): present, not read.
    Other,
}

/// `pkg/msg/Type` and `pkg/Type` to `pkg/Type`; a bare `Type` in package `pkg` to
/// `pkg/Type` (`Header` is std_msgs'); the package of `root` for bare names.
fn normalise(name: &str, package: &str) -> String {
    let parts: Vec<&str> = name.split('/').collect();
    match parts.as_slice() {
        [pkg, "msg", ty] => format!("{pkg}/{ty}"),
        [pkg, ty] => format!("{pkg}/{ty}"),
        ["Header"] => "std_msgs/Header".to_string(),
        [ty] => format!("{package}/{ty}"),
        _ => name.to_string(),
    }
}

fn package_of(name: &str) -> &str {
    name.split('/').next().unwrap_or_default()
}

/// Splits a type token into its element type and arity: `float64[9]`, `uint8[]`,
/// `int32[<=4]`, `string<=10`, `string<=10[]`.
fn split_type(token: &str) -> Result<(&str, Arity), String> {
    let (base, arity) = match token.find('[') {
        None => (token, Arity::One),
        Some(open) => {
            let inner = token[open + 1..]
                .strip_suffix(']')
                .ok_or_else(|| format!("type `{token}`: unclosed `[`"))?;
            let arity = if inner.is_empty() || inner.starts_with("<=") {
                Arity::Sequence
            } else {
                Arity::Array(
                    inner
                        .parse()
                        .map_err(|_| format!("type `{token}`: array size `{inner}`"))?,
                )
            };
            (&token[..open], arity)
        }
    };
    let base = match base.find("<=") {
        Some(at) if base.starts_with("string") || base.starts_with("wstring") => &base[..at],
        _ => base,
    };
    Ok((base, arity))
}

/// One line of a definition: a field (type, name), or None for blank lines, comments
/// and constants (`TYPE NAME=VALUE`). Default values after the name are ignored.
fn parse_line(line: &str) -> Result<Option<(&str, &str)>, String> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return Ok(None);
    }
    let (ty, rest) = line
        .split_once(char::is_whitespace)
        .ok_or_else(|| format!("line `{line}`: a type and a field name"))?;
    let rest = rest.trim_start();
    let end = rest
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(rest.len());
    let (name, after) = rest.split_at(end);
    if name.is_empty() {
        return Err(format!("line `{line}`: a field name after `{ty}`"));
    }
    if after.trim_start().starts_with('=') {
        return Ok(None);
    }
    Ok(Some((ty, name)))
}

impl MsgSchema {
    /// Parses the schema text of message type `root` (`pkg/msg/Type`).
    pub fn parse(root: &str, text: &str) -> Result<Self, String> {
        let root = normalise(root, "");
        let mut sections: Vec<(String, Vec<&str>)> = vec![(root.clone(), Vec::new())];
        let mut want_header = false;
        for line in text.lines() {
            let t = line.trim();
            if t.len() >= 3 && t.bytes().all(|b| b == b'=') {
                want_header = true;
                continue;
            }
            if want_header {
                if t.is_empty() {
                    continue;
                }
                let name = t
                    .strip_prefix("MSG:")
                    .ok_or_else(|| format!("`MSG: pkg/Type` after a `===` line, found `{t}`"))?;
                sections.push((normalise(name.trim(), ""), Vec::new()));
                want_header = false;
                continue;
            }
            if let Some(last) = sections.last_mut() {
                last.1.push(line);
            }
        }
        let mut index: HashMap<String, usize> = HashMap::new();
        for (i, (name, _)) in sections.iter().enumerate() {
            index.entry(name.clone()).or_insert(i);
        }
        let mut defs = Vec::with_capacity(sections.len());
        for (name, lines) in &sections {
            let package = package_of(name);
            let mut fields = Vec::new();
            for line in lines {
                let Some((ty, field)) = parse_line(line).map_err(|e| format!("`{name}`: {e}"))?
                else {
                    continue;
                };
                let (base, arity) = split_type(ty).map_err(|e| format!("`{name}`: {e}"))?;
                let base = if base == "wstring" || base == "wchar" {
                    return Err(format!(
                        "`{name}`: field `{field}` of type `{base}` (wide strings are not supported)"
                    ));
                } else if let Some(p) = Prim::parse(base) {
                    Base::Prim(p)
                } else {
                    let full = normalise(base, package);
                    Base::Msg(*index.get(&full).ok_or_else(|| {
                        format!("`{name}`: field `{field}` of type `{base}`, which the schema does not define")
                    })?)
                };
                fields.push(Field {
                    name: field.to_string(),
                    base,
                    arity,
                });
            }
            if fields.is_empty() {
                // An empty message still takes one byte on the wire, as ROS 2's
                // generated code gives it a placeholder member.
                fields.push(Field {
                    name: "structure_needs_at_least_one_member".into(),
                    base: Base::Prim(Prim::U8),
                    arity: Arity::One,
                });
            }
            defs.push(Def {
                name: name.clone(),
                fields,
            });
        }
        let mut schema = Self {
            defs,
            fixed: Vec::new(),
        };
        schema.check_acyclic()?;
        let mut memo = vec![None; schema.defs.len()];
        schema.fixed = (0..schema.defs.len())
            .map(|i| schema.fixed_sizes(i, &mut memo))
            .collect();
        Ok(schema)
    }

    /// A message that holds itself other than through a sequence has no finite size.
    fn check_acyclic(&self) -> Result<(), String> {
        // 0 unvisited, 1 on the stack, 2 done.
        fn visit(s: &MsgSchema, i: usize, state: &mut [u8]) -> Result<(), String> {
            match state[i] {
                1 => return Err(format!("`{}` contains itself", s.defs[i].name)),
                2 => return Ok(()),
                _ => {}
            }
            state[i] = 1;
            for f in &s.defs[i].fields {
                if let (Base::Msg(j), Arity::One | Arity::Array(_)) = (f.base, f.arity) {
                    visit(s, j, state)?;
                }
            }
            state[i] = 2;
            Ok(())
        }
        let mut state = vec![0u8; self.defs.len()];
        (0..self.defs.len()).try_for_each(|i| visit(self, i, &mut state))
    }

    /// The sizes of one value of definition `def` by start offset modulo 8, if its
    /// layout is fixed (no strings, no sequences, arrays of messages not longer than
    /// [`MAX_FIXED_ARRAY`]); `memo` holds the answers so far. Terminates: definitions
    /// hold each other only acyclically but through sequences, which end the walk.
    fn fixed_sizes(
        &self,
        def: usize,
        memo: &mut [Option<Option<[usize; 8]>>],
    ) -> Option<[usize; 8]> {
        if let Some(known) = memo[def] {
            return known;
        }
        let mut sizes = Some([0; 8]);
        'starts: for start in 0..8usize {
            let mut at = start;
            for f in &self.defs[def].fields {
                let n = match f.arity {
                    Arity::One => 1,
                    Arity::Array(n) => n,
                    Arity::Sequence => {
                        sizes = None;
                        break 'starts;
                    }
                };
                let step = match f.base {
                    Base::Prim(Prim::String) => None,
                    Base::Prim(_) if n == 0 => Some(0),
                    Base::Prim(p) => n.checked_mul(p.size()).map(|len| {
                        let pad = at.next_multiple_of(p.size()) - at;
                        pad + len
                    }),
                    Base::Msg(_) if n > MAX_FIXED_ARRAY => None,
                    Base::Msg(j) => self.fixed_sizes(j, memo).and_then(|inner| {
                        let mut end = at;
                        for _ in 0..n {
                            end = end.checked_add(inner[end % 8])?;
                        }
                        Some(end - at)
                    }),
                };
                match step.and_then(|step| at.checked_add(step)) {
                    Some(end) => at = end,
                    None => {
                        sizes = None;
                        break 'starts;
                    }
                }
            }
            if let Some(sizes) = sizes.as_mut() {
                sizes[start] = at - start;
            }
        }
        memo[def] = Some(sizes);
        sizes
    }

    /// The root message's type, `pkg/Type`.
    pub fn name(&self) -> &str {
        &self.defs[0].name
    }

    /// Whether the root message has a top-level field `name`.
    pub fn has(&self, name: &str) -> bool {
        self.defs[0].fields.iter().any(|f| f.name == name)
    }

    /// Resolves a dotted path (`twist.twist.linear.x`); names match exactly, else
    /// ignoring ASCII case (`K` finds CameraInfo's `k`). Every level but the last must
    /// be a single message.
    pub fn path(&self, dotted: &str) -> Result<Path, String> {
        let mut def = 0;
        let mut out = Vec::new();
        let parts: Vec<&str> = dotted.split('.').collect();
        for (n, part) in parts.iter().enumerate() {
            let fields = &self.defs[def].fields;
            let i = fields
                .iter()
                .position(|f| f.name == *part)
                .or_else(|| {
                    fields
                        .iter()
                        .position(|f| f.name.eq_ignore_ascii_case(part))
                })
                .ok_or_else(|| format!("no field `{part}` in `{}`", self.defs[def].name))?;
            out.push(i);
            let last = n + 1 == parts.len();
            match (fields[i].base, fields[i].arity, last) {
                (_, _, true) => {}
                (Base::Msg(j), Arity::One, false) => def = j,
                _ => {
                    return Err(format!(
                        "`{part}` of `{}` is not a message",
                        self.defs[def].name
                    ));
                }
            }
        }
        Ok(Path(out))
    }

    /// Describes the type of the field at `path`: "float64", "uint8[]", a message name.
    pub fn type_of(&self, path: &Path) -> String {
        let Some(field) = self.field(path) else {
            return String::new();
        };
        let base = match field.base {
            Base::Prim(p) => p.name().to_string(),
            Base::Msg(j) => self.defs[j].name.clone(),
        };
        match field.arity {
            Arity::One => base,
            Arity::Array(n) => format!("{base}[{n}]"),
            Arity::Sequence => format!("{base}[]"),
        }
    }

    fn field(&self, path: &Path) -> Option<&Field> {
        let mut def = 0;
        let mut field = None;
        for &i in &path.0 {
            let f = self.defs.get(def)?.fields.get(i)?;
            if let Base::Msg(j) = f.base {
                def = j;
            }
            field = Some(f);
        }
        field
    }

    /// Whether the field at `path` is one number (or bool).
    pub fn is_number(&self, path: &Path) -> bool {
        self.field(path).is_some_and(|f| {
            f.arity == Arity::One && matches!(f.base, Base::Prim(p) if p != Prim::String)
        })
    }

    /// Whether the field at `path` is one string.
    pub fn is_text(&self, path: &Path) -> bool {
        self.field(path)
            .is_some_and(|f| f.arity == Arity::One && f.base == Base::Prim(Prim::String))
    }

    /// Whether the field at `path` is an array or sequence of bytes.
    pub fn is_bytes(&self, path: &Path) -> bool {
        self.field(path).is_some_and(|f| {
            f.arity != Arity::One && matches!(f.base, Base::Prim(Prim::U8 | Prim::I8))
        })
    }

    /// Whether the field at `path` is an array or sequence of numbers.
    pub fn is_numbers(&self, path: &Path) -> bool {
        self.field(path).is_some_and(|f| {
            f.arity != Arity::One && matches!(f.base, Base::Prim(p) if p != Prim::String)
        })
    }

    /// Reads the fields at `paths` from one CDR message, in one pass (in the message's
    /// order, whatever the order asked; nested paths under the same message read in the
    /// same visit); the values come back in the order asked. The message is read only as
    /// far as the last field asked.
    pub fn read<'a>(&self, data: &'a [u8], paths: &[&Path]) -> Result<Vec<Value<'a>>, String> {
        let mut r = Cdr::new(data)?;
        let mut order: Vec<usize> = (0..paths.len()).collect();
        order.sort_by(|&a, &b| paths[a].0.cmp(&paths[b].0));
        if paths.iter().any(|p| p.0.is_empty()) {
            return Err("an empty field path".into());
        }
        let mut out = vec![Value::Other; paths.len()];
        self.walk(&mut r, 0, 0, paths, &order, false, &mut out)?;
        Ok(out)
    }

    /// Reads, inside one message of definition `def`, the fields that `order` (indices
    /// into `paths`, sorted by path) names at `level`; with `to_end` the reader is left
    /// after the whole message, else after the last field read.
    #[expect(
        clippy::too_many_arguments,
        reason = "one recursive walk, its state passed down"
    )]
    fn walk<'a>(
        &self,
        r: &mut Cdr<'a>,
        def: usize,
        level: usize,
        paths: &[&Path],
        order: &[usize],
        to_end: bool,
        out: &mut [Value<'a>],
    ) -> Result<(), String> {
        let fields = &self.defs[def].fields;
        let mut next = 0;
        let mut k = 0;
        while k < order.len() {
            let i = paths[order[k]].0[level];
            let end = k + order[k..]
                .iter()
                .take_while(|&&g| paths[g].0[level] == i)
                .count();
            let group = &order[k..end];
            let f = fields
                .get(i)
                .ok_or_else(|| format!("no field {i} in `{}`", self.defs[def].name))?;
            for g in &fields[next..i] {
                self.skip(r, g, level)?;
            }
            // Sorted, a path that ends here comes before any that go on inside it.
            if paths[group[0]].0.len() == level + 1 {
                if group.iter().any(|&g| paths[g].0.len() > level + 1) {
                    return Err(format!("field `{}` asked with a field inside it", f.name));
                }
                let v = self.value(r, f, level)?;
                for &g in group {
                    out[g] = v.clone();
                }
            } else {
                let (Base::Msg(j), Arity::One) = (f.base, f.arity) else {
                    return Err(format!("`{}` is not a message", f.name));
                };
                if level + 1 > MAX_DEPTH {
                    return Err(format!("messages nested deeper than {MAX_DEPTH}"));
                }
                self.walk(
                    r,
                    j,
                    level + 1,
                    paths,
                    group,
                    to_end || end < order.len(),
                    out,
                )?;
            }
            next = i + 1;
            k = end;
        }
        if to_end {
            for g in &fields[next.min(fields.len())..] {
                self.skip(r, g, level)?;
            }
        }
        Ok(())
    }

    fn value<'a>(&self, r: &mut Cdr<'a>, f: &Field, depth: usize) -> Result<Value<'a>, String> {
        match (f.base, f.arity) {
            (Base::Prim(Prim::String), Arity::One) => r.string().map(Value::Text),
            (Base::Prim(p), Arity::One) => r.number(p).map(Value::Number),
            (Base::Prim(Prim::U8 | Prim::I8), arity) => {
                let n = self.count(r, arity, 1)?;
                r.take(n).map(Value::Bytes)
            }
            (Base::Prim(p), arity) if p != Prim::String => {
                let n = self.count(r, arity, p.size())?;
                (0..n)
                    .map(|_| r.number(p))
                    .collect::<Result<_, _>>()
                    .map(Value::Numbers)
            }
            _ => self.skip(r, f, depth).map(|()| Value::Other),
        }
    }

    /// The element count of a non-scalar field (reading a sequence's prefix), checked
    /// against the bytes left: at least `min` bytes an element.
    fn count(&self, r: &mut Cdr<'_>, arity: Arity, min: usize) -> Result<usize, String> {
        let n = match arity {
            Arity::One => 1,
            Arity::Array(n) => n,
            Arity::Sequence => r.u32()? as usize,
        };
        if n.saturating_mul(min.max(1)) > r.left() {
            return Err(format!(
                "{n} elements of at least {} bytes at byte {}, with {} bytes left",
                min.max(1),
                r.pos + 4,
                r.left()
            ));
        }
        Ok(n)
    }

    fn skip(&self, r: &mut Cdr<'_>, f: &Field, depth: usize) -> Result<(), String> {
        if depth > MAX_DEPTH {
            return Err(format!("messages nested deeper than {MAX_DEPTH}"));
        }
        match f.base {
            Base::Prim(Prim::String) => {
                let n = self.count(r, f.arity, 4)?;
                for _ in 0..n {
                    r.string()?;
                }
            }
            Base::Prim(p) => {
                let n = self.count(r, f.arity, p.size())?;
                if n > 0 {
                    r.align(p.size());
                    r.take(n * p.size())?;
                }
            }
            Base::Msg(j) => {
                let n = self.count(r, f.arity, 1)?;
                if let Some(sizes) = self.fixed[j] {
                    for _ in 0..n {
                        r.take(sizes[r.pos % 8])?;
                    }
                } else {
                    for _ in 0..n {
                        for g in &self.defs[j].fields {
                            self.skip(r, g, depth + 1)?;
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// A CDR message being read.
struct Cdr<'a> {
    /// The bytes after the encapsulation header (alignment counts from here).
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn new(data: &'a [u8]) -> Result<Self, String> {
        if data.len() < 4 {
            return Err(format!(
                "a 4-byte CDR encapsulation header, found {} bytes",
                data.len()
            ));
        }
        let little = match (data[0], data[1]) {
            (0, 0) => false,
            (0, 1) => true,
            (0, 2 | 3) => {
                return Err("plain CDR, found parameter-list CDR (PL_CDR)".into());
            }
            (0, 6..=11) => return Err("plain CDR, found XCDR2".into()),
            (a, b) => return Err(format!("a CDR encapsulation header, found {a:02x} {b:02x}")),
        };
        Ok(Self {
            body: &data[4..],
            pos: 0,
            little,
        })
    }

    fn left(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    fn align(&mut self, n: usize) {
        self.pos = self.pos.next_multiple_of(n);
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.body.len());
        match end {
            Some(end) => {
                let s = &self.body[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(format!(
                "{n} bytes at byte {}, the message has {}",
                self.pos + 4,
                self.body.len() + 4
            )),
        }
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], String> {
        self.align(N);
        let s = self.take(N)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    fn u32(&mut self) -> Result<u32, String> {
        self.fixed::<4>().map(u32::from_le_bytes)
    }

    fn number(&mut self, p: Prim) -> Result<f64, String> {
        Ok(match p {
            Prim::Bool | Prim::U8 => f64::from(self.take(1)?[0]),
            Prim::I8 => f64::from(self.take(1)?[0] as i8),
            Prim::I16 => f64::from(i16::from_le_bytes(self.fixed()?)),
            Prim::U16 => f64::from(u16::from_le_bytes(self.fixed()?)),
            Prim::I32 => f64::from(i32::from_le_bytes(self.fixed()?)),
            Prim::U32 => f64::from(u32::from_le_bytes(self.fixed()?)),
            Prim::I64 => i64::from_le_bytes(self.fixed()?) as f64,
            Prim::U64 => u64::from_le_bytes(self.fixed()?) as f64,
            Prim::F32 => f64::from(f32::from_le_bytes(self.fixed()?)),
            Prim::F64 => f64::from_le_bytes(self.fixed()?),
            Prim::String => return Err("a number, found a string".into()),
        })
    }

    /// A string's bytes without the terminating NUL.
    fn string(&mut self) -> Result<&'a [u8], String> {
        let n = self.u32()? as usize;
        let s = self.take(n)?;
        Ok(s.strip_suffix(&[0]).unwrap_or(s))
    }
}

/// Writes CDR (little endian, the encapsulation header first), for harl's own ROS 2
/// output.
#[derive(Debug)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self {
            buf: vec![0, 1, 0, 0],
        }
    }
}

impl CdrWriter {
    fn align(&mut self, n: usize) {
        let body = self.buf.len() - 4;
        self.buf.resize(4 + body.next_multiple_of(n), 0);
    }

    /// An int32.
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A uint32.
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A float64.
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A bool.
    pub fn bool(&mut self, v: bool) -> &mut Self {
        self.buf.push(u8::from(v));
        self
    }

    /// A uint8.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    /// A string (length with the terminating NUL, the bytes, the NUL).
    pub fn string(&mut self, v: &str) -> &mut Self {
        self.u32(v.len() as u32 + 1);
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
        self
    }

    /// A sequence of bytes (`uint8[]`).
    pub fn bytes(&mut self, v: &[u8]) -> &mut Self {
        self.u32(v.len() as u32);
        self.buf.extend_from_slice(v);
        self
    }

    /// A fixed-size array of float64 (no count).
    pub fn f64_array(&mut self, v: &[f64]) -> &mut Self {
        for &x in v {
            self.f64(x);
        }
        self
    }

    /// A sequence of float64 (an optional value: empty or one element).
    pub fn f64_seq(&mut self, v: &[f64]) -> &mut Self {
        self.u32(v.len() as u32);
        for &x in v {
            self.f64(x);
        }
        self
    }

    /// The message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const IMU: &str = "std_msgs/Header header\nfloat64 x # comment\nint32 FLAG=3\nstring s \"d#\"\nuint8[] data\nfloat64[3] v\nNested[<=2] n\n\
================================================================================\n\
MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
================================================================================\n\
MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n\
================================================================================\n\
MSG: pkg/Nested\nint16 a\n";

    fn message(little: bool) -> Vec<u8> {
        // Built by hand, field by field, with the alignment padding spelled out.
        let mut b = vec![0, u8::from(little), 0, 0];
        let put = |b: &mut Vec<u8>, bytes: &[u8]| {
            if little {
                b.extend_from_slice(bytes)
            } else {
                b.extend(bytes.iter().rev())
            }
        };
        put(&mut b, &7i32.to_le_bytes()); // sec, body 0..4
        put(&mut b, &9u32.to_le_bytes()); // nanosec 4..8
        put(&mut b, &4u32.to_le_bytes()); // frame_id length 8..12
        b.extend_from_slice(b"cam\0"); // 12..16
        put(&mut b, &2.5f64.to_le_bytes()); // x: aligned at 16
        put(&mut b, &3u32.to_le_bytes()); // s length 24..28
        b.extend_from_slice(b"hi\0"); // 28..31
        b.push(0); // pad to 32
        put(&mut b, &3u32.to_le_bytes()); // data count 32..36
        b.extend_from_slice(&[1, 2, 3]); // 36..39
        b.extend_from_slice(&[0; 1]); // pad to 40
        for v in [1.0f64, -2.0, 3.5] {
            put(&mut b, &v.to_le_bytes()); // 40..64
        }
        put(&mut b, &2u32.to_le_bytes()); // n count 64..68
        put(&mut b, &(-4i16).to_le_bytes()); // 68..70
        put(&mut b, &5i16.to_le_bytes()); // 70..72
        b
    }

    #[test]
    fn fields_by_path_in_both_byte_orders() {
        let s = MsgSchema::parse("pkg/msg/Top", IMU).expect("schema");
        assert_eq!(s.name(), "pkg/Top");
        let stamp = s.path("header.stamp.nanosec").expect("path");
        let x = s.path("x").expect("x");
        let text = s.path("s").expect("s");
        let data = s.path("data").expect("data");
        let v = s.path("v").expect("v");
        assert!(s.is_number(&stamp) && s.is_number(&x) && s.is_text(&text));
        assert!(s.is_bytes(&data) && s.is_numbers(&v) && !s.is_number(&v));
        assert_eq!(s.type_of(&v), "float64[3]");
        for little in [true, false] {
            let m = message(little);
            let got = s.read(&m, &[&x, &text, &data, &v]).expect("read");
            assert_eq!(
                got,
                vec![
                    Value::Number(2.5),
                    Value::Text(b"hi"),
                    Value::Bytes(&[1, 2, 3]),
                    Value::Numbers(vec![1.0, -2.0, 3.5])
                ],
                "little endian {little}"
            );
            assert_eq!(
                s.read(&m, &[&stamp]).expect("stamp"),
                vec![Value::Number(9.0)]
            );
        }
        assert!(s.path("header.frame_id.x").is_err());
        assert!(s.path("nope").is_err());
        assert!(s.path("n.a").is_err(), "a sequence is not a message");
        assert_eq!(
            s.read(&message(true), &[&v, &x]).expect("any order"),
            vec![Value::Numbers(vec![1.0, -2.0, 3.5]), Value::Number(2.5)]
        );
        let sec = s.path("header.stamp.sec").expect("sec");
        let frame = s.path("header.frame_id").expect("frame_id");
        assert_eq!(
            s.read(&message(false), &[&x, &stamp, &frame, &sec, &stamp])
                .expect("siblings under one message, in any order"),
            vec![
                Value::Number(2.5),
                Value::Number(9.0),
                Value::Text(b"cam"),
                Value::Number(7.0),
                Value::Number(9.0)
            ]
        );
        let header = s.path("header").expect("header");
        assert!(
            s.read(&message(true), &[&header, &sec]).is_err(),
            "a message and a field inside it"
        );
    }

    #[test]
    fn fixed_layouts_are_skipped_from_any_offset() {
        // `m` has a fixed layout whose size depends on where it starts (a byte, then
        // an 8-aligned float64, then a byte); `pre` moves its start through every offset
        // modulo 8. Reading `after` skips `m` by the precomputed sizes.
        let text = "uint8[] pre\nMixed[2] m\nfloat64 after\n\
================================================================================\n\
MSG: pkg/Mixed\nuint8 a\nfloat64 b\nuint8 c\n";
        let s = MsgSchema::parse("pkg/Top", text).expect("schema");
        assert!(s.fixed[1].is_some() && s.fixed[0].is_none());
        let after = s.path("after").expect("after");
        for n in 0..9u8 {
            let pre: Vec<u8> = (0..n).collect();
            let mut w = CdrWriter::default();
            w.bytes(&pre);
            for k in 0..2u8 {
                w.u8(k).f64(f64::from(k) + 0.5).u8(k + 10);
            }
            w.f64(-1.25 - f64::from(n));
            let m = w.finish();
            assert_eq!(
                s.read(&m, &[&after]).expect("read"),
                vec![Value::Number(-1.25 - f64::from(n))],
                "{n} bytes before the array"
            );
            assert!(s.read(&m[..m.len() - 9], &[&after]).is_err());
        }
    }

    #[test]
    fn bad_schemas_are_refused() {
        for (text, why) in [
            ("Missing m\n", "does not define"),
            ("wstring w\n", "wide strings"),
            ("int32\n", "a type and a field name"),
            ("float64[x] v\n", "array size"),
            ("===\nfloat64 x\n", "MSG:"),
            (
                "pkg/A a\n===\nMSG: pkg/A\npkg/B b\n===\nMSG: pkg/B\nA a\n",
                "contains itself",
            ),
        ] {
            let e = MsgSchema::parse("pkg/msg/Top", text).expect_err(text);
            assert!(e.contains(why), "{text}: {e}");
        }
        // A sequence of itself is finite.
        assert!(MsgSchema::parse("pkg/msg/Tree", "Tree[] children\n").is_ok());
    }

    #[test]
    fn damaged_messages_are_errors_not_panics() {
        let s = MsgSchema::parse("pkg/msg/Top", IMU).expect("schema");
        let all: Vec<Path> = ["x", "s", "data", "v", "n"]
            .iter()
            .map(|p| s.path(p).expect("path"))
            .collect();
        let paths: Vec<&Path> = all.iter().collect();
        let m = message(true);
        assert!(s.read(&m, &paths).is_ok());
        let stamp = s.path("header.stamp.sec").expect("stamp");
        assert!(s.read(&m, &[&stamp]).is_ok());
        for cut in 0..m.len() {
            assert!(s.read(&m[..cut], &paths).is_err(), "cut at {cut}");
            assert_eq!(
                s.read(&m[..cut], &[&stamp]).is_ok(),
                cut >= 8,
                "cut at {cut}"
            );
        }
        for i in 0..m.len() * 8 {
            let mut bad = m.clone();
            bad[i / 8] ^= 1 << (i % 8);
            let _ = s.read(&bad, &paths);
        }
        let tree = MsgSchema::parse("pkg/msg/Tree", "Tree[] children\n").expect("tree");
        let deep: Vec<u8> = [0u8, 1, 0, 0]
            .into_iter()
            .chain(std::iter::repeat_n([1u8, 0, 0, 0], 10_000).flatten())
            .collect();
        let kids = tree.path("children").expect("path");
        let e = tree.read(&deep, &[&kids]).expect_err("too deep");
        assert!(e.contains("nested deeper"), "{e}");
        let huge = [0u8, 1, 0, 0, 0xff, 0xff, 0xff, 0xff];
        assert!(tree.read(&huge, &[&kids]).is_err());
        assert!(
            s.read(&[0, 2, 0, 0], &paths)
                .expect_err("pl")
                .contains("PL_CDR")
        );
    }

    #[test]
    fn the_writer_reads_back() {
        let s = MsgSchema::parse(
            "pkg/msg/W",
            "int32 a\nfloat64 b\nbool c\nfloat64[<=1] d\nuint32 e\nstring f\nuint8[] g\nuint8 h\nfloat64[2] i\n",
        )
        .expect("schema");
        let mut w = CdrWriter::default();
        w.i32(-3).f64(1.25).bool(true).f64_seq(&[4.5]).u32(8);
        w.string("abc").bytes(&[7, 8]).u8(9).f64_array(&[0.5, -0.5]);
        let m = w.finish();
        let paths: Vec<Path> = ["a", "b", "c", "d", "e", "f", "g", "h", "i"]
            .iter()
            .map(|p| s.path(p).expect("path"))
            .collect();
        let got = s.read(&m, &paths.iter().collect::<Vec<_>>()).expect("read");
        assert_eq!(
            got,
            vec![
                Value::Number(-3.0),
                Value::Number(1.25),
                Value::Number(1.0),
                Value::Numbers(vec![4.5]),
                Value::Number(8.0),
                Value::Text(b"abc"),
                Value::Bytes(&[7, 8]),
                Value::Number(9.0),
                Value::Numbers(vec![0.5, -0.5]),
            ]
        );
    }
}
