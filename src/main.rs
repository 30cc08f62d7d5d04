fn main() {
    println!("pilcod: see `pilcod --help` once the CLI lands");
}
