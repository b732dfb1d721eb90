fn main() {
    println!("diffpolicy");
}
