//! OpenCV FileStorage files (YAML and XML), as `cv::FileStorage` writes them: nested maps,
//! scalars, flow sequences and `opencv-matrix` nodes. A reader for calibrations from other
//! systems, and a writer (for rollscan's own exports and the tests' round trips).
//!
//! Only what OpenCV writes is read: the YAML header `%YAML:1.0` or `%YAML 1.2`, block maps by
//! indentation, `!!opencv-matrix` maps with `rows`, `cols`, `dt` and `data`, flow sequences of
//! scalars (which may run over several lines). Anything else is an error naming the line.
//! Bounds: a matrix has at most 64 rows and columns, and exactly rows × cols finite values; maps
//! nest at most 16 deep.

use std::fmt::Write as _;

/// A FileStorage node.
#[derive(Clone, Debug, PartialEq)]
pub enum Node {
    Map(Vec<(String, Node)>),
    Seq(Vec<Node>),
    Matrix(Matrix),
    Int(i64),
    Real(f64),
    Str(String),
}

/// An `opencv-matrix`: row-major values, widened to f64 (float32 ones exactly).
#[derive(Clone, Debug, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    /// OpenCV's element type code: `d` (f64), `f` (f32), `i` (i32), …
    pub dt: String,
    pub data: Vec<f64>,
}

/// Largest matrix side accepted.
pub const MAX_MATRIX_SIDE: usize = 64;
/// Deepest nesting of maps accepted.
pub const MAX_DEPTH: usize = 16;

impl Node {
    pub fn get(&self, key: &str) -> Option<&Node> {
        match self {
            Node::Map(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Node::Int(i) => Some(*i as f64),
            Node::Real(r) => Some(*r),
            _ => None,
        }
    }

    pub fn kind(&self) -> &'static str {
        match self {
            Node::Map(_) => "a map",
            Node::Seq(_) => "a sequence",
            Node::Matrix(_) => "a matrix",
            Node::Int(_) => "an integer",
            Node::Real(_) => "a real number",
            Node::Str(_) => "a string",
        }
    }
}

/// Parses a FileStorage file, YAML or XML (told apart by its first bytes).
pub fn parse(text: &str) -> Result<Node, String> {
    let t = text.trim_start_matches('\u{feff}').trim_start();
    if t.starts_with("<?xml") || t.starts_with("<opencv_storage") {
        parse_xml(t)
    } else if t.starts_with("%YAML") {
        parse_yaml(t)
    } else {
        Err("not an OpenCV FileStorage file (no %YAML or <?xml header)".into())
    }
}

fn scalar(s: &str) -> Node {
    let s = s.trim();
    if let Ok(i) = s.parse::<i64>() {
        return Node::Int(i);
    }
    if let Ok(r) = s.parse::<f64>()
        && r.is_finite()
        && !s.eq_ignore_ascii_case("inf")
        && !s.eq_ignore_ascii_case("nan")
    {
        return Node::Real(r);
    }
    let unq = s
        .strip_prefix('"')
        .and_then(|x| x.strip_suffix('"'))
        .unwrap_or(s);
    Node::Str(unq.to_string())
}

fn matrix_from_map(map: &[(String, Node)], at: &str) -> Result<Matrix, String> {
    let get = |k: &str| map.iter().find(|(n, _)| n == k).map(|(_, v)| v);
    let dim = |k: &str| -> Result<usize, String> {
        match get(k) {
            Some(Node::Int(v)) if *v >= 1 && *v as usize <= MAX_MATRIX_SIDE => Ok(*v as usize),
            Some(v) => Err(format!(
                "{at}: {k}: must be an integer in [1, {MAX_MATRIX_SIDE}], not {v:?}"
            )),
            None => Err(format!("{at}: opencv-matrix without {k}")),
        }
    };
    let (rows, cols) = (dim("rows")?, dim("cols")?);
    let dt = match get("dt") {
        Some(Node::Str(s)) => s.clone(),
        _ => return Err(format!("{at}: opencv-matrix without dt")),
    };
    if !matches!(dt.as_str(), "d" | "f" | "i" | "s" | "w" | "u" | "c") {
        return Err(format!("{at}: dt: unknown element type {dt:?}"));
    }
    let data: Vec<f64> = match get("data") {
        Some(Node::Seq(v)) => v
            .iter()
            .map(|n| n.as_f64().filter(|x| x.is_finite()))
            .collect::<Option<_>>()
            .ok_or_else(|| format!("{at}: data: every value must be a finite number"))?,
        _ => return Err(format!("{at}: opencv-matrix without data")),
    };
    if data.len() != rows * cols {
        return Err(format!(
            "{at}: data: {} values for a {rows} × {cols} matrix",
            data.len()
        ));
    }
    for k in map.iter().map(|(k, _)| k.as_str()) {
        if !matches!(k, "rows" | "cols" | "dt" | "data") {
            return Err(format!("{at}: unknown matrix field {k:?}"));
        }
    }
    // float32 values are written with 9 significant digits: round them to the float32 value
    // the writer had, so a reader sees exactly what OpenCV stored.
    let data = if dt == "f" {
        data.into_iter().map(|v| v as f32 as f64).collect()
    } else {
        data
    };
    Ok(Matrix {
        rows,
        cols,
        dt,
        data,
    })
}

// ---- YAML ----

struct Line {
    no: usize,
    indent: usize,
    text: String,
}

/// Logical lines: comments and blank lines dropped, flow sequences joined.
fn yaml_lines(text: &str) -> Result<Vec<Line>, String> {
    let mut out: Vec<Line> = Vec::new();
    let mut open = 0i32;
    for (k, raw) in text.lines().enumerate() {
        let no = k + 1;
        if k == 0 && raw.starts_with("%YAML") {
            continue;
        }
        let t = raw.trim_end();
        let body = t.trim_start();
        if body.is_empty() || body.starts_with('#') || body == "---" || body == "..." {
            continue;
        }
        if open > 0 {
            let last = out.last_mut().expect("an open sequence has a line");
            last.text.push(' ');
            last.text.push_str(body);
        } else {
            out.push(Line {
                no,
                indent: t.len() - body.len(),
                text: body.to_string(),
            });
        }
        open += body.matches('[').count() as i32 - body.matches(']').count() as i32;
        if open < 0 {
            return Err(format!("line {no}: unbalanced ']'"));
        }
    }
    if open > 0 {
        return Err("unterminated '[' at the end of the file".into());
    }
    Ok(out)
}

fn parse_yaml(text: &str) -> Result<Node, String> {
    let lines = yaml_lines(text)?;
    let mut pos = 0;
    let node = yaml_map(&lines, &mut pos, 0, 0)?;
    if pos < lines.len() {
        return Err(format!("line {}: unexpected indentation", lines[pos].no));
    }
    Ok(node)
}

fn yaml_map(lines: &[Line], pos: &mut usize, indent: usize, depth: usize) -> Result<Node, String> {
    if depth > MAX_DEPTH {
        return Err(format!(
            "line {}: nested more than {MAX_DEPTH} levels deep",
            lines.get(*pos).map_or(0, |l| l.no)
        ));
    }
    let mut map = Vec::new();
    while *pos < lines.len() && lines[*pos].indent == indent {
        let l = &lines[*pos];
        if l.text.starts_with("- ") || l.text == "-" {
            return Err(format!("line {}: block sequences are not supported", l.no));
        }
        let (key, rest) = l
            .text
            .split_once(':')
            .ok_or_else(|| format!("line {}: expected `key: value`", l.no))?;
        let key = key.trim().trim_matches('"').to_string();
        if key.is_empty() {
            return Err(format!("line {}: empty key", l.no));
        }
        if map.iter().any(|(k, _)| *k == key) {
            return Err(format!("line {}: {key}: appears twice", l.no));
        }
        let rest = rest.trim();
        *pos += 1;
        let value = if rest.is_empty() || rest.starts_with("!!") {
            let tag = rest.strip_prefix("!!").unwrap_or("");
            let child = lines.get(*pos).map(|c| c.indent).unwrap_or(0);
            if child <= indent {
                return Err(format!("line {}: {key}: no value", l.no));
            }
            let Node::Map(inner) = yaml_map(lines, pos, child, depth + 1)? else {
                unreachable!("yaml_map returns a map")
            };
            match tag {
                "" => Node::Map(inner),
                "opencv-matrix" => {
                    Node::Matrix(matrix_from_map(&inner, &format!("line {}: {key}", l.no))?)
                }
                other => return Err(format!("line {}: {key}: unknown tag !!{other}", l.no)),
            }
        } else if let Some(inner) = rest.strip_prefix('[') {
            let inner = inner
                .strip_suffix(']')
                .ok_or_else(|| format!("line {}: {key}: unterminated sequence", l.no))?;
            Node::Seq(
                inner
                    .split(',')
                    .map(str::trim)
                    .filter(|s| !s.is_empty())
                    .map(scalar)
                    .collect(),
            )
        } else if rest.starts_with('{') {
            return Err(format!("line {}: {key}: flow maps are not supported", l.no));
        } else {
            scalar(rest)
        };
        map.push((key, value));
    }
    Ok(Node::Map(map))
}

// ---- XML ----

fn parse_xml(text: &str) -> Result<Node, String> {
    let doc = roxmltree::Document::parse(text).map_err(|e| format!("not valid XML: {e}"))?;
    let root = doc.root_element();
    if root.tag_name().name() != "opencv_storage" {
        return Err(format!(
            "the root element is <{}>, not <opencv_storage>",
            root.tag_name().name()
        ));
    }
    xml_node(root, 0)
}

fn xml_node(e: roxmltree::Node, depth: usize) -> Result<Node, String> {
    if depth > MAX_DEPTH {
        return Err(format!("nested more than {MAX_DEPTH} levels deep"));
    }
    let at = || {
        format!(
            "line {}: <{}>",
            e.document().text_pos_at(e.range().start).row,
            e.tag_name().name()
        )
    };
    let children: Vec<roxmltree::Node> = e.children().filter(|c| c.is_element()).collect();
    if e.attribute("type_id") == Some("opencv-matrix") {
        let mut map = Vec::new();
        for c in &children {
            let name = c.tag_name().name().to_string();
            let text = c.text().unwrap_or("").trim();
            let v = if name == "data" {
                Node::Seq(text.split_whitespace().map(scalar).collect())
            } else {
                scalar(text)
            };
            map.push((name, v));
        }
        return Ok(Node::Matrix(matrix_from_map(&map, &at())?));
    }
    if let Some(t) = e.attribute("type_id") {
        return Err(format!("{}: unknown type_id {t:?}", at()));
    }
    if children.is_empty() {
        let text = e.text().unwrap_or("").trim();
        let parts: Vec<&str> = text.split_whitespace().collect();
        return Ok(if parts.len() > 1 && !text.starts_with('"') {
            Node::Seq(parts.into_iter().map(scalar).collect())
        } else {
            scalar(text)
        });
    }
    if children.iter().all(|c| c.tag_name().name() == "_") {
        return Ok(Node::Seq(
            children
                .iter()
                .map(|c| xml_node(*c, depth + 1))
                .collect::<Result<_, _>>()?,
        ));
    }
    let mut map: Vec<(String, Node)> = Vec::new();
    for c in children {
        let name = c.tag_name().name().to_string();
        if map.iter().any(|(k, _)| *k == name) {
            return Err(format!("{}: <{name}> appears twice", at()));
        }
        map.push((name, xml_node(c, depth + 1)?));
    }
    Ok(Node::Map(map))
}

// ---- writers ----

/// Shortest round-trip form, with a decimal point so OpenCV reads it as real.
fn real(v: f64) -> String {
    let s = format!("{v:?}");
    if s.contains('.') || s.contains('e') || s.contains("inf") || s.contains("NaN") {
        s
    } else {
        format!("{s}.")
    }
}

/// Writes `node` (a map) as FileStorage YAML.
pub fn to_yaml(node: &Node) -> String {
    fn write(out: &mut String, key: &str, n: &Node, indent: usize) {
        let pad = " ".repeat(indent);
        match n {
            Node::Map(m) => {
                let _ = writeln!(out, "{pad}{key}:");
                for (k, v) in m {
                    write(out, k, v, indent + 3);
                }
            }
            Node::Matrix(m) => {
                let _ = writeln!(out, "{pad}{key}: !!opencv-matrix");
                let p = " ".repeat(indent + 3);
                let data: Vec<String> = m.data.iter().map(|&v| real(v)).collect();
                let _ = writeln!(
                    out,
                    "{p}rows: {}\n{p}cols: {}\n{p}dt: {}",
                    m.rows, m.cols, m.dt
                );
                let _ = writeln!(out, "{p}data: [ {} ]", data.join(", "));
            }
            Node::Seq(s) => {
                let items: Vec<String> = s.iter().map(flat).collect();
                let _ = writeln!(out, "{pad}{key}: [ {} ]", items.join(", "));
            }
            other => {
                let _ = writeln!(out, "{pad}{key}: {}", flat(other));
            }
        }
    }
    let mut out = String::from("%YAML:1.0\n---\n");
    if let Node::Map(m) = node {
        for (k, v) in m {
            write(&mut out, k, v, 0);
        }
    }
    out
}

fn flat(n: &Node) -> String {
    match n {
        Node::Int(i) => i.to_string(),
        Node::Real(r) => real(*r),
        Node::Str(s) => format!("\"{s}\""),
        other => format!("{other:?}"),
    }
}

/// Writes `node` (a map) as FileStorage XML.
pub fn to_xml(node: &Node) -> String {
    fn write(out: &mut String, key: &str, n: &Node, indent: usize) {
        let pad = " ".repeat(indent);
        match n {
            Node::Map(m) => {
                let _ = writeln!(out, "{pad}<{key}>");
                for (k, v) in m {
                    write(out, k, v, indent + 2);
                }
                let _ = writeln!(out, "{pad}</{key}>");
            }
            Node::Matrix(m) => {
                let data: Vec<String> = m.data.iter().map(|&v| real(v)).collect();
                let _ = writeln!(
                    out,
                    "{pad}<{key} type_id=\"opencv-matrix\"><rows>{}</rows><cols>{}</cols><dt>{}</dt>\n{pad}  <data>{}</data></{key}>",
                    m.rows,
                    m.cols,
                    m.dt,
                    data.join(" ")
                );
            }
            Node::Seq(s) => {
                let items: Vec<String> = s.iter().map(flat).collect();
                let _ = writeln!(out, "{pad}<{key}>{}</{key}>", items.join(" "));
            }
            other => {
                let _ = writeln!(out, "{pad}<{key}>{}</{key}>", flat(other));
            }
        }
    }
    let mut out = String::from("<?xml version=\"1.0\"?>\n<opencv_storage>\n");
    if let Node::Map(m) = node {
        for (k, v) in m {
            write(&mut out, k, v, 0);
        }
    }
    out.push_str("</opencv_storage>\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaml_matrix_over_lines_and_old_header() {
        let t = "%YAML:1.0\n---\nK: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1., 2.5,\n       -3e-2, 4 ]\nsize: [ 640, 480 ]\nname: \"cam\"\n";
        let n = parse(t).unwrap();
        let Some(Node::Matrix(m)) = n.get("K") else {
            panic!("{n:?}")
        };
        assert_eq!(m.data, vec![1.0, 2.5, -0.03, 4.0]);
        assert_eq!(
            n.get("size"),
            Some(&Node::Seq(vec![Node::Int(640), Node::Int(480)]))
        );
        assert_eq!(n.get("name"), Some(&Node::Str("cam".into())));
    }

    #[test]
    fn round_trip_through_both_writers() {
        let n = Node::Map(vec![
            (
                "dev".into(),
                Node::Map(vec![
                    (
                        "R".into(),
                        Node::Matrix(Matrix {
                            rows: 1,
                            cols: 3,
                            dt: "d".into(),
                            data: vec![0.1, -1.0 / 3.0, 1e-300],
                        }),
                    ),
                    ("w".into(), Node::Int(1280)),
                    ("e".into(), Node::Real(0.25)),
                ]),
            ),
            ("s".into(), Node::Str("x".into())),
        ]);
        assert_eq!(parse(&to_yaml(&n)).unwrap(), n);
        assert_eq!(parse(&to_xml(&n)).unwrap(), n);
    }

    fn deep_yaml() -> String {
        let mut t = String::from("%YAML:1.0\n");
        for d in 0..40 {
            t += &format!("{}k{d}:\n", " ".repeat(d));
        }
        t + &format!("{}v: 1\n", " ".repeat(40))
    }

    #[test]
    fn malformed_files_name_the_line() {
        for (t, want) in [
            (
                "%YAML:1.0\nK: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1, 2, 3 ]\n",
                "3 values for a 2 × 2",
            ),
            (
                "%YAML:1.0\nK: !!opencv-matrix\n   rows: 100000\n   cols: 2\n   dt: d\n   data: [ 1 ]\n",
                "rows",
            ),
            ("%YAML:1.0\nK: [ 1, 2\n", "unterminated"),
            ("%YAML:1.0\nK 5\n", "line 2"),
            ("%YAML:1.0\na: 1\na: 2\n", "appears twice"),
            (&deep_yaml(), "nested more than 16"),
            (
                "<?xml version=\"1.0\"?><opencv_storage><K type_id=\"opencv-matrix\"><rows>1</rows><cols>2</cols><dt>d</dt><data>1 nan</data></K></opencv_storage>",
                "finite",
            ),
            ("hello", "not an OpenCV FileStorage"),
        ] {
            let e = parse(t).unwrap_err();
            assert!(e.contains(want), "{t:?}: {e}");
        }
    }
}
