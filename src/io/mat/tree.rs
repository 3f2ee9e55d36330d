//! The variable tree of a MAT file: class, dims and struct fields, recursively. Shown by
//! `mocapfix mat-tree` and compared in tests with what scipy reports (the same rules as
//! tests/fixtures/mat_trees.py: struct fields are described from the first element, cells by
//! their first four elements).

use super::array::{Array, Class, Kind};
use serde::Serialize;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TreeNode {
    pub class: String,
    pub dims: Vec<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fields: Option<Vec<(String, Option<TreeNode>)>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub elements: Option<Vec<TreeNode>>,
}

/// How many cell elements a tree describes.
const CELL_ELEMENTS: usize = 4;

pub fn tree(a: &Array) -> TreeNode {
    let class = a.class_name().to_owned();
    let mut node = TreeNode {
        class,
        dims: a.dims.clone(),
        fields: None,
        elements: None,
    };
    match &a.kind {
        Kind::Struct { fields, values, .. } | Kind::Object { fields, values, .. } => {
            node.fields = Some(
                fields
                    .iter()
                    .enumerate()
                    .map(|(i, f)| (f.clone(), values.get(i).filter(|_| a.numel() > 0).map(tree)))
                    .collect(),
            );
        }
        Kind::Cell(cells) => {
            node.elements = Some(cells.iter().take(CELL_ELEMENTS).map(tree).collect());
        }
        Kind::Raw { .. } => node.dims = vec![1, 1],
        _ => {}
    }
    if a.class() == Some(Class::Sparse) {
        node.class = "sparse".into();
    }
    node
}

/// A readable, indented rendering of a tree.
pub fn render(name: &str, node: &TreeNode, indent: usize, out: &mut String) {
    let dims = node
        .dims
        .iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("x");
    out.push_str(&format!(
        "{:indent$}{name}  {} {dims}\n",
        "",
        node.class,
        indent = indent
    ));
    if let Some(fields) = &node.fields {
        for (f, sub) in fields {
            match sub {
                Some(s) => render(&format!(".{f}"), s, indent + 2, out),
                None => out.push_str(&format!("{:indent$}.{f}\n", "", indent = indent + 2)),
            }
        }
    }
    if let Some(el) = &node.elements {
        for (i, e) in el.iter().enumerate() {
            render(&format!("{{{}}}", i + 1), e, indent + 2, out);
        }
    }
}
