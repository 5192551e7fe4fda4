//! What the `e57` crate (0.11) drops between the XML it reads and the XML it writes, put back from the file's own:
//! a date written without a value (libE57Format writes an unset date as an empty `dateTimeValue`, which the crate
//! reads as no date at all) — the file's `creationDateTime` and each scan's `acquisitionStart` and
//! `acquisitionEnd`, matched by the scan's GUID.

use roxmltree::{Document, Node};

const ROOT_DATES: [&str; 1] = ["creationDateTime"];
const SCAN_DATES: [&str; 2] = ["acquisitionStart", "acquisitionEnd"];

fn child<'a, 'i>(node: Node<'a, 'i>, name: &str) -> Option<Node<'a, 'i>> {
    node.children().find(|n| n.has_tag_name(name))
}

fn guid<'a>(scan: Node<'a, '_>) -> Option<&'a str> {
    child(scan, "guid").and_then(|g| g.text())
}

fn scans<'a, 'i>(doc: &'a Document<'i>) -> impl Iterator<Item = Node<'a, 'i>> {
    doc.root_element()
        .children()
        .filter(|n| n.has_tag_name("data3D"))
        .flat_map(|d| d.children().filter(|n| n.has_tag_name("vectorChild")))
}

/// Where a child goes in `node`: just before its closing tag.
fn before_close(node: Node<'_, '_>, xml: &str) -> usize {
    let end = node.range().end;
    xml[..end].rfind("</").unwrap_or(end)
}

/// `written` with every element of the lists above that `original` has and `written` lacks.
pub fn restore_dropped(original: &str, written: String) -> String {
    let (Ok(from), Ok(to)) = (Document::parse(original), Document::parse(&written)) else {
        return written;
    };
    let mut inserts: Vec<(usize, &str)> = Vec::new();
    let text = |n: Node<'_, '_>| &original[n.range()];
    for name in ROOT_DATES {
        if let (Some(kept), None) = (child(from.root_element(), name), child(to.root_element(), name)) {
            inserts.push((before_close(to.root_element(), &written), text(kept)));
        }
    }
    for scan in scans(&to) {
        let Some(source) = scans(&from).find(|s| guid(*s).is_some() && guid(*s) == guid(scan)) else { continue };
        for name in SCAN_DATES {
            if let (Some(kept), None) = (child(source, name), child(scan, name)) {
                inserts.push((before_close(scan, &written), text(kept)));
            }
        }
    }
    if inserts.is_empty() {
        return written;
    }
    inserts.sort_by_key(|(at, _)| std::cmp::Reverse(*at));
    let mut out = written.clone();
    for (at, element) in inserts {
        out.insert_str(at, &format!("{element}\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_dates_come_back_where_they_were() {
        let original = r#"<e57Root type="Structure" xmlns="http://www.astm.org/COMMIT/E57/2010-e57-v1.0"><creationDateTime type="Structure"><dateTimeValue type="Float"/></creationDateTime><data3D type="Vector"><vectorChild type="Structure"><guid type="String"><![CDATA[{a}]]></guid><acquisitionStart type="Structure"><dateTimeValue type="Float"/></acquisitionStart></vectorChild></data3D></e57Root>"#;
        let written = r#"<e57Root type="Structure" xmlns="http://www.astm.org/COMMIT/E57/2010-e57-v1.0"><data3D type="Vector"><vectorChild type="Structure"><guid type="String"><![CDATA[{a}]]></guid></vectorChild></data3D></e57Root>"#;
        let out = restore_dropped(original, written.to_string());
        let doc = Document::parse(&out).unwrap();
        assert!(child(doc.root_element(), "creationDateTime").is_some(), "{out}");
        let scan = scans(&doc).next().unwrap();
        assert!(child(scan, "acquisitionStart").is_some() && child(scan, "acquisitionEnd").is_none(), "{out}");
        assert_eq!(restore_dropped(&out, out.clone()), out, "nothing twice");
    }
}
