//! The multipart body of a `POST /v1/localize`, as a client builds it (RFC 7578): the
//! `request` JSON part first, then the `image` part.
//!
//! Owns: the body's bytes. Never: sending it.

/// The body and its `Content-Type` for `image` bytes (JPEG or PNG, told apart by their
/// signature) and the `request` JSON.
pub fn multipart_body(
    image: &[u8],
    image_name: &str,
    request: &serde_json::Value,
) -> (String, Vec<u8>) {
    // A boundary that cannot occur in the parts: its hex tail is checked against the image
    // (a JSON text cannot hold one, as the boundary has no quote and JSON escapes CR/LF).
    let mut seed = std::process::id() as u64 ^ 0x9e37_79b9_7f4a_7c15;
    let boundary = loop {
        let candidate = format!("evsbox-{seed:016x}");
        if !contains(image, candidate.as_bytes()) {
            break candidate;
        }
        seed = seed.wrapping_mul(0x5851_f42d_4c95_7f2d).wrapping_add(1);
    };
    let content_type = if image.starts_with(b"\x89PNG") {
        "image/png"
    } else {
        "image/jpeg"
    };
    let file_name = image_name.replace(['"', '\r', '\n'], "_");
    let mut body = Vec::new();
    body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"request\"\r\nContent-Type: application/json\r\n\r\n").as_bytes());
    body.extend_from_slice(request.to_string().as_bytes());
    body.extend_from_slice(format!("\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"{file_name}\"\r\nContent-Type: {content_type}\r\n\r\n").as_bytes());
    body.extend_from_slice(image);
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    haystack.windows(needle.len()).any(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_boundary_never_occurs_in_the_image() {
        let (first, _) = multipart_body(b"\x89PNG....", "a", &serde_json::json!({}));
        let first = first.split("boundary=").nth(1).unwrap().to_string();
        // An image that happens to hold the boundary the body would have used.
        let mut image = b"\xFF\xD8".to_vec();
        image.extend_from_slice(format!("--{first}").as_bytes());
        let (content_type, body) = multipart_body(&image, "q\"x", &serde_json::json!({"id": 1}));
        let boundary = content_type.split("boundary=").nth(1).unwrap();
        assert_ne!(boundary, first);
        let text = String::from_utf8_lossy(&body);
        assert_eq!(text.matches(&format!("--{boundary}")).count(), 3);
        assert!(
            text.contains("filename=\"q_x\""),
            "a quote cannot end the name early"
        );
        assert!(text.contains("Content-Type: image/jpeg"));
        assert!(text.contains("{\"id\":1}"));
    }
}
